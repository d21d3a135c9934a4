//! Robust high-order control barrier functions (the paper's HOCBFD).
//!
//! For a barrier `h` of relative degree `m` with linear class-K functions
//! `alpha_i(y) = k_i y`, the psi series (eq. series) is
//! `psi_0 = h`, `psi_i = d/dt psi_{i-1} + k_i psi_{i-1}`, the time derivative taken
//! along `x' = f + g u + M w` with `w` held constant. Its last member splits as
//! (eq. HOCBFD)
//!
//! ```text
//! psi_m(x, u, w) = Lg Lf^{m-1} h(x) . u  +  Psi(x)  +  P(x, w),     P(x, 0) = 0
//! ```
//!
//! and the robust row (eq. HOCBD2) is `Lg Lf^{m-1} h . u >= -Psi(x) - P(x, w_opt)`
//! with `w_opt = argmin_{w in W} P(x, w)`. For `m = 1`, `P = LM h . w` is linear in
//! `w`; for `m = 2`, `P = c(x) . w + w' Q(x) w` is quadratic, with
//!
//! ```text
//! c = M'(grad Lf h) + M' H f + (k1 + k2) M' grad h,   Q = M' H M,   H = hess h
//! Psi = Lf^2 h + (k1 + k2) Lf h + k1 k2 h
//! ```
//!
//! With a rate bound (`disturbance.rate_bound = [L_1, ..]`, `|dw_k/dt| <= L_k`) the
//! derivative of `psi_1(x, w) = Lf h + LM h . w + k1 h` also takes `LM h . dw/dt`, whose
//! minimum over the rates is `-sum_k L_k |L_{M_k} h|`, independent of `w`; so the row
//! of relative degree 2 becomes
//! `Lg Lf h . u >= -Psi(x) - P(x, w_opt) + sum_k L_k |L_{M_k} h|`, still exact
//! (`psi_0 = h` is free of `w`, so rows of relative degree 1 are unchanged).
//!
//! These come from first and second derivatives of `h` and the Jacobian of `f`:
//! closed form for the built-in shapes and systems, differentiated symbolically at
//! load for those written in the scenario file ([`crate::symbolic`]), and from
//! `num-dual` as the reference; tests hold them equal, and equal to the formulas the
//! paper prints.

use crate::error::{Error, Result};
use crate::expr::Func1;
use crate::expr::Program;
use crate::interval::Interval;
use crate::jit::CompiledTape;
use crate::limits::*;
use crate::symbolic::Scalar;
use crate::symbolic::{Graph, Node, NodeId, SymbolicError};
use crate::system::{BoxSet, Dynamics, System, SystemAt};
use num_dual::DualNum;

/// One linear constraint `a . u >= b`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Constraint {
    pub a: [f64; MAX_INPUTS],
    pub b: f64,
}

/// The constraint rows of the expert at one state, on the stack.
#[derive(Clone, Debug)]
pub struct RowSet {
    pub len: usize,
    pub rows: [Constraint; MAX_BARRIERS],
}

impl RowSet {
    pub fn rows(&self) -> &[Constraint] {
        &self.rows[..self.len]
    }

    /// The largest violation `max_i (b_i - a_i . u)^+` of `u`.
    pub fn violation(&self, u: &[f64]) -> f64 {
        self.rows()
            .iter()
            .map(|c| c.b - (0..u.len()).map(|j| c.a[j] * u[j]).sum::<f64>())
            .fold(0.0, f64::max)
    }
}

/// The geometry of a barrier; `h >= 0` is the safe side.
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    /// `h = sum_j (x[states[j]] - center[j])^2 - radius_sq`: outside a disc (ball).
    Circle {
        states: Vec<usize>,
        center: Vec<f64>,
        radius_sq: f64,
    },
    /// `h = normal . x - offset`: one side of a hyperplane.
    HalfSpace { normal: Vec<f64>, offset: f64 },
    /// `h = program(x) - margin`: written in the scenario file, over the states
    /// (`margin` is 0 there; DAgger's more cautious teacher raises it).
    Expr { program: Program, margin: f64 },
}

impl Shape {
    /// A barrier written as an expression over `n` states; refused, naming the
    /// barrier, when it has no second derivative (the rows of relative degree 2 need
    /// its Hessian).
    pub fn expr(program: Program, n: usize) -> std::result::Result<Shape, SymbolicError> {
        let mut graph = Graph::new();
        let h = graph.add_program(&program);
        for i in 0..n {
            let d = graph.derivative(h, i)?;
            for k in i..n {
                graph.derivative(d, k)?;
            }
        }
        Ok(Shape::Expr {
            program,
            margin: 0.0,
        })
    }
}

/// A barrier of relative degree 1 or 2 with gains `k_i` of `alpha_i(y) = k_i y`.
#[derive(Clone, Debug, PartialEq)]
pub struct Barrier {
    pub name: String,
    pub shape: Shape,
    pub relative_degree: usize,
    /// `k_1 .. k_m`; unused entries are zero.
    pub gains: [f64; 2],
}

/// `h`, its gradient and Hessian at one state.
#[derive(Clone, Debug)]
pub struct BarrierAt {
    pub h: f64,
    pub grad: [f64; MAX_STATES],
    pub hess: [[f64; MAX_STATES]; MAX_STATES],
}

impl Barrier {
    /// `h(x)` for any scalar type.
    pub fn h<D: DualNum<Primitive = f64>>(&self, x: &[D]) -> D {
        match &self.shape {
            Shape::Circle {
                states,
                center,
                radius_sq,
            } => {
                let mut acc = D::from(-*radius_sq);
                for (s, c) in states.iter().zip(center) {
                    let d = x[*s].clone() - *c;
                    acc += d.clone() * d;
                }
                acc
            }
            Shape::HalfSpace { normal, offset } => {
                let mut acc = D::from(-*offset);
                for (xi, a) in x.iter().zip(normal) {
                    acc += xi.clone() * *a;
                }
                acc
            }
            Shape::Expr {
                program, margin, ..
            } => program.eval(x) - *margin,
        }
    }

    /// `h`, gradient and Hessian by automatic differentiation (num-dual).
    pub fn at_autodiff(&self, x: &[f64]) -> BarrierAt {
        use nalgebra::DVector;
        use num_dual::{hessian, Dual2DVec64};
        let n = x.len();
        let (h, grad, hess) = hessian(
            |v: DVector<Dual2DVec64>| self.h(v.as_slice()),
            &DVector::from_column_slice(x),
        );
        let mut b = BarrierAt {
            h,
            grad: [0.0; MAX_STATES],
            hess: [[0.0; MAX_STATES]; MAX_STATES],
        };
        for i in 0..n {
            b.grad[i] = grad[i];
            for k in 0..n {
                b.hess[i][k] = hess[(i, k)];
            }
        }
        b
    }

    /// The reference row at `x`: every derivative from automatic differentiation
    /// (num-dual), assembled by the module docs' formulas. The compiled rows
    /// ([`RowsTape`]) are the one path of the rows; tests hold them equal to this, and
    /// [`Barrier::check`] reads it at load.
    pub fn row_autodiff(&self, sys: &System, x: &[f64]) -> RobustRow {
        RobustRow::from_derivatives(self, sys, &sys.at_autodiff(x), &self.at_autodiff(x))
    }

    /// Refuses a barrier whose relative degree is not the configured one, or whose
    /// `psi_m` couples `u` and `w` (then the row is not linear in `u` for the worst `w`),
    /// checked at the given sample states.
    pub fn check(&self, sys: &System, samples: &[Vec<f64>]) -> Result<()> {
        const TOL: f64 = 1e-9;
        let err = |message: String| Error::Barrier {
            name: self.name.clone(),
            message,
        };
        let mut max_u_gain: f64 = 0.0;
        for x in samples {
            let row = self.row_autodiff(sys, x);
            let lg_h = row.lg_h[..sys.m()]
                .iter()
                .fold(0.0f64, |a, v| a.max(v.abs()));
            if self.relative_degree == 2 && lg_h > TOL {
                return Err(err(format!(
                    "configured with relative_degree = 2, but Lg h = {lg_h:.3e} != 0 at x = {x:?}: \
                     the input appears in the first derivative (relative degree 1)"
                )));
            }
            if row.coupling > TOL {
                return Err(err(format!(
                    "psi_{} couples u and w (d2 psi / du dw = {:.3e} at x = {x:?}); \
                     the robust row would not be linear in u, refused",
                    self.relative_degree, row.coupling
                )));
            }
            let gain = row.lg_lf_h[..sys.m()]
                .iter()
                .fold(0.0f64, |a, v| a.max(v.abs()));
            max_u_gain = max_u_gain.max(gain);
        }
        if max_u_gain <= TOL {
            return Err(err(format!(
                "the input does not appear in psi_{m} at any sampled state: the relative degree \
                 is higher than the configured {m}",
                m = self.relative_degree
            )));
        }
        Ok(())
    }
}

/// The pieces of `psi_m` at one state (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct RobustRow {
    pub relative_degree: usize,
    pub gains: [f64; 2],
    pub m: usize,
    pub l: usize,
    pub h: f64,
    pub lf_h: f64,
    pub lm_h: [f64; MAX_DISTURBANCES],
    pub lg_h: [f64; MAX_INPUTS],
    /// The coefficient of `u` in `psi_m`: `Lg Lf^{m-1} h`.
    pub lg_lf_h: [f64; MAX_INPUTS],
    /// `Psi(x)`: the part of `psi_m` that depends on `x` alone.
    pub psi_x: f64,
    /// `P(x, w) = p_lin . w + w' p_quad w`.
    pub p_lin: [f64; MAX_DISTURBANCES],
    pub p_quad: [[f64; MAX_DISTURBANCES]; MAX_DISTURBANCES],
    /// `max |d2 psi_m / du_j dw_k|`; must be zero for the row to be valid.
    pub coupling: f64,
    /// `sum_k L_k |L_{M_k} h|`: what the worst `dw/dt` within the rate bound takes from
    /// `psi_2` (zero for relative degree 1, whose `psi_0 = h` is free of `w`, and for
    /// the paper's constant `w`).
    pub rate_term: f64,
}

impl RobustRow {
    /// Assembles the row from the derivatives of the system and the barrier.
    pub fn from_derivatives(barrier: &Barrier, sys: &System, at: &SystemAt, b: &BarrierAt) -> Self {
        let (n, m, l) = (sys.n(), sys.m(), sys.l());
        let mm = &sys.disturbance_matrix;
        let dot = |a: &[f64; MAX_STATES], c: &[f64; MAX_STATES]| -> f64 {
            (0..n).map(|i| a[i] * c[i]).sum()
        };
        let col_g = |j: usize| -> [f64; MAX_STATES] {
            let mut c = [0.0; MAX_STATES];
            for i in 0..n {
                c[i] = at.g[i][j];
            }
            c
        };
        let col_m = |k: usize| -> [f64; MAX_STATES] {
            let mut c = [0.0; MAX_STATES];
            for i in 0..n {
                c[i] = mm[i][k];
            }
            c
        };
        let mut row = RobustRow {
            relative_degree: barrier.relative_degree,
            gains: barrier.gains,
            m,
            l,
            h: b.h,
            lf_h: dot(&b.grad, &at.f),
            lm_h: [0.0; MAX_DISTURBANCES],
            lg_h: [0.0; MAX_INPUTS],
            lg_lf_h: [0.0; MAX_INPUTS],
            psi_x: 0.0,
            p_lin: [0.0; MAX_DISTURBANCES],
            p_quad: [[0.0; MAX_DISTURBANCES]; MAX_DISTURBANCES],
            coupling: 0.0,
            rate_term: 0.0,
        };
        for k in 0..l {
            row.lm_h[k] = dot(&b.grad, &col_m(k));
        }
        if barrier.relative_degree == 2 {
            row.rate_term = rate_term(&row.lm_h, &sys.rate_bound, l);
        }
        for j in 0..m {
            row.lg_h[j] = dot(&b.grad, &col_g(j));
        }
        let k1 = barrier.gains[0];
        if barrier.relative_degree == 1 {
            // psi_1 = Lf h + Lg h u + LM h w + k1 h
            row.lg_lf_h = row.lg_h;
            row.psi_x = row.lf_h + k1 * row.h;
            row.p_lin = row.lm_h;
            return row;
        }
        let k2 = barrier.gains[1];
        // H v for the vectors we need.
        let hess_times = |v: &[f64; MAX_STATES]| -> [f64; MAX_STATES] {
            let mut r = [0.0; MAX_STATES];
            for i in 0..n {
                r[i] = (0..n).map(|k| b.hess[i][k] * v[k]).sum();
            }
            r
        };
        // grad(Lf h) = H f + Jf' grad h
        let hf = hess_times(&at.f);
        let mut grad_lf_h = hf;
        for i in 0..n {
            for k in 0..n {
                grad_lf_h[i] += at.jf[k][i] * b.grad[k];
            }
        }
        for j in 0..m {
            row.lg_lf_h[j] = dot(&grad_lf_h, &col_g(j)) + k1 * row.lg_h[j];
        }
        let lf2_h = dot(&grad_lf_h, &at.f);
        row.psi_x = lf2_h + (k1 + k2) * row.lf_h + k1 * k2 * row.h;
        for k in 0..l {
            let mk = col_m(k);
            let hmk = hess_times(&mk);
            row.p_lin[k] = dot(&grad_lf_h, &mk) + dot(&hf, &mk) + (k1 + k2) * row.lm_h[k];
            for q in 0..l {
                row.p_quad[k][q] = dot(&hmk, &col_m(q));
            }
            for j in 0..m {
                row.coupling = row.coupling.max(dot(&hmk, &col_g(j)).abs());
            }
        }
        row
    }

    /// `P(x, w)`: the part of `psi_m` that depends on `w`.
    pub fn p(&self, w: &[f64]) -> f64 {
        let mut p = 0.0;
        for k in 0..self.l {
            p += self.p_lin[k] * w[k];
            for q in 0..self.l {
                p += w[k] * self.p_quad[k][q] * w[q];
            }
        }
        p
    }

    /// `psi_m(x, u, w)`.
    pub fn psi_m(&self, u: &[f64], w: &[f64]) -> f64 {
        let au: f64 = (0..self.m).map(|j| self.lg_lf_h[j] * u[j]).sum();
        au + self.psi_x + self.p(w)
    }

    /// `[psi_0, .., psi_{m-1}]` at disturbance `w` (they are free of `u`).
    pub fn psi_series(&self, w: &[f64]) -> Vec<f64> {
        let mut psi = vec![self.h];
        if self.relative_degree == 2 {
            let lm_w: f64 = (0..self.l).map(|k| self.lm_h[k] * w[k]).sum();
            psi.push(self.lf_h + lm_w + self.gains[0] * self.h);
        }
        psi
    }

    /// `min_{j < m} min_{w in W} psi_j`: non-negative iff `x` lies in
    /// `C_1 n .. n C_m` for every `w` in `W`, the set the paper's Theorem (HOCBFD)
    /// keeps invariant. `psi_1` is linear in `w`, so its minimum is at a vertex.
    pub fn safe_set_margin(&self, w_box: &BoxSet) -> f64 {
        self.psi_1_margin(w_box, f64::min)
    }

    /// `min(h, max_{w in W} psi_1)`: non-negative iff `x` lies in `C_1 n C_2(w)` for
    /// some `w` in `W`, the union of the sets that the theorem keeps invariant, one
    /// for each constant disturbance. Under a constant `w*` a trajectory from the
    /// robust safe set stays in `C_1 n C_2(w*)`, not in the robust safe set, so this
    /// union is where the certificate must prove the rows.
    pub fn union_set_margin(&self, w_box: &BoxSet) -> f64 {
        self.psi_1_margin(w_box, f64::max)
    }

    /// `min_{w in W} psi_1(x, w)` (relative degree 2; `h` for relative degree 1): the
    /// value whose sign the barrier's row keeps, and whose size says whether the
    /// state lies in the barrier's layer (docs/certify.md).
    pub fn min_psi_1(&self, w_box: &BoxSet) -> f64 {
        if self.relative_degree != 2 {
            return self.h;
        }
        let w_term: f64 = (0..self.l)
            .map(|k| (self.lm_h[k] * w_box.lower[k]).min(self.lm_h[k] * w_box.upper[k]))
            .sum();
        self.lf_h + w_term + self.gains[0] * self.h
    }

    /// `min(h, psi_1)` at the vertex of `W` that `pick` (`min` or `max`) chooses per
    /// channel: `psi_1` is affine in `w`, so its extremes over the box are there.
    fn psi_1_margin(&self, w_box: &BoxSet, pick: fn(f64, f64) -> f64) -> f64 {
        let mut margin = self.h;
        if self.relative_degree == 2 {
            let w_term: f64 = (0..self.l)
                .map(|k| pick(self.lm_h[k] * w_box.lower[k], self.lm_h[k] * w_box.upper[k]))
                .sum();
            margin = margin.min(self.lf_h + w_term + self.gains[0] * self.h);
        }
        margin
    }

    /// `w_opt = argmin_{w in W} P(x, w)` and `P(x, w_opt)`, exactly.
    pub fn worst_case(&self, w_box: &BoxSet) -> ([f64; MAX_DISTURBANCES], f64) {
        minimize_box_quadratic(&self.p_lin, &self.p_quad, w_box)
    }
}

/// Every barrier's robust row as one tape over the state: the psi series of a system
/// written in the file, differentiated symbolically at load ([`crate::symbolic`]).
/// With `L_v s = grad s . v`, for relative degree 2 (the module docs' formulas):
///
/// ```text
/// a_j = L_{g_j} Lf h + k1 L_{g_j} h,   Psi = Lf^2 h + (k1 + k2) Lf h + k1 k2 h
/// c_k = L_{M_k} Lf h + Lf L_{M_k} h + (k1 + k2) L_{M_k} h,   Q_kq = L_{M_q} L_{M_k} h
/// ```
///
/// and the coupling `L_{g_j} L_{M_k} h`; for relative degree 1, `a = Lg h`,
/// `Psi = Lf h + k1 h`, `c = LM h`. Shared subexpressions (`sin theta`, `x1 - 4`) are
/// computed once for all barriers. Tests hold it equal to [`RobustRow::new`].
#[derive(Clone, Debug, PartialEq)]
pub struct RowsTape {
    code: CompiledTape,
    m: usize,
    l: usize,
    rate_bound: [f64; MAX_DISTURBANCES],
    /// Per barrier: `Q` is diagonal by construction (its off-diagonal entries fold to
    /// the constant 0), so the worst `w` is each channel's own.
    separable: Vec<bool>,
    /// Per barrier and channel: `-1 / (2 Q_kk)` where `Q_kk` is a constant whose
    /// reciprocal is exact (a power of two), so that the worst `w`, `-c / (2 Q_kk)`, is a
    /// product with the same bits as the quotient.
    worst_w_scale: Vec<[Option<f64>; MAX_DISTURBANCES]>,
}

impl RowsTape {
    /// Outputs per barrier: `h`, `Lf h`, `LM h` (l), `Lg h` (m), `a` (m), `Psi`, `c` (l),
    /// `Q` (l x l), the coupling (m x l).
    pub fn per_barrier(m: usize, l: usize) -> usize {
        3 + 2 * l + 2 * m + l * l + m * l
    }

    /// Where `LM h`, `a`, `Psi`, `c` and `Q` start in a barrier's outputs.
    fn offsets(m: usize, l: usize) -> Offsets {
        let a = 2 + l + m;
        Offsets {
            lm: 2,
            a,
            psi: a + m,
            c: a + m + 1,
            q: a + m + 1 + l,
        }
    }

    pub fn new(system: &System, barriers: &[Barrier]) -> std::result::Result<Self, SymbolicError> {
        let rows = RowsGraph::new(system, barriers)?;
        let (m, l) = (system.m(), system.l());
        let (per, q_at) = (Self::per_barrier(m, l), Self::offsets(m, l).q);
        let separable = (0..barriers.len())
            .map(|i| {
                let q = &rows.outputs[i * per + q_at..i * per + q_at + l * l];
                (0..l).all(|k| {
                    (0..l).all(|j| j == k || rows.graph.node(q[k * l + j]) == Node::Const(0.0))
                })
            })
            .collect();
        let worst_w_scale = (0..barriers.len())
            .map(|i| {
                let mut scale = [None; MAX_DISTURBANCES];
                for (k, s) in scale[..l].iter_mut().enumerate() {
                    if let Node::Const(q) =
                        rows.graph.node(rows.outputs[i * per + q_at + k * l + k])
                    {
                        *s = exact_reciprocal(2.0 * q).map(|r| -r);
                    }
                }
                scale
            })
            .collect();
        Ok(RowsTape {
            separable,
            worst_w_scale,
            code: CompiledTape::new(rows.graph.tape(&rows.outputs)?),
            m: system.m(),
            l: system.l(),
            rate_bound: system.rate_bound,
        })
    }
}

/// The rows' pieces as nodes of one expression graph, before they are compiled: what
/// [`RowsTape`] compiles, what [`crate::held_step`] differentiates once more, and what
/// `cbfd check-certificate` evaluates on its own arithmetic.
pub struct RowsGraph {
    pub graph: Graph,
    /// `f` (n nodes) and the columns of `g` (m x n nodes).
    pub f: Vec<NodeId>,
    pub gain: Vec<Vec<NodeId>>,
    /// Per barrier, in order, [`RowsTape::per_barrier`] nodes.
    pub outputs: Vec<NodeId>,
}

impl RowsGraph {
    pub fn new(system: &System, barriers: &[Barrier]) -> std::result::Result<Self, SymbolicError> {
        let (n, m, l) = (system.n(), system.m(), system.l());
        let mut g = Graph::new();
        let (f, gain) = system_nodes(&mut g, &system.dynamics);
        let channel: Vec<Vec<NodeId>> = (0..l)
            .map(|k| {
                (0..n)
                    .map(|i| g.constant(system.disturbance_matrix[i][k]))
                    .collect()
            })
            .collect();
        let lie = |g: &mut Graph,
                   s: NodeId,
                   v: &[NodeId]|
         -> std::result::Result<NodeId, SymbolicError> {
            let mut acc = g.constant(0.0);
            for (i, vi) in v.iter().enumerate() {
                let d = g.derivative(s, i)?;
                let t = g.mul(d, *vi);
                acc = g.add(acc, t);
            }
            Ok(acc)
        };
        let mut outputs = Vec::new();
        for b in barriers {
            let h = shape_node(&mut g, &b.shape, n);
            let (k1, k2) = (g.constant(b.gains[0]), g.constant(b.gains[1]));
            let lf_h = lie(&mut g, h, &f)?;
            let lm_h = channel
                .iter()
                .map(|c| lie(&mut g, h, c))
                .collect::<std::result::Result<Vec<_>, _>>()?;
            let lg_h = gain
                .iter()
                .map(|c| lie(&mut g, h, c))
                .collect::<std::result::Result<Vec<_>, _>>()?;
            let zero = g.constant(0.0);
            let (mut a, psi_x, mut c, mut q, mut coupling);
            if b.relative_degree == 1 {
                a = lg_h.clone();
                let k1h = g.mul(k1, h);
                psi_x = g.add(lf_h, k1h);
                c = lm_h.clone();
                q = vec![zero; l * l];
                coupling = vec![zero; m * l];
            } else {
                let (k12, k1k2) = (g.add(k1, k2), g.mul(k1, k2));
                a = Vec::with_capacity(m);
                for (gj, lg_hj) in gain.iter().zip(&lg_h) {
                    let t = lie(&mut g, lf_h, gj)?;
                    let k = g.mul(k1, *lg_hj);
                    a.push(g.add(t, k));
                }
                let lf2_h = lie(&mut g, lf_h, &f)?;
                let (t1, t2) = (g.mul(k12, lf_h), g.mul(k1k2, h));
                let s = g.add(lf2_h, t1);
                psi_x = g.add(s, t2);
                c = Vec::with_capacity(l);
                q = Vec::with_capacity(l * l);
                coupling = Vec::with_capacity(m * l);
                for (ck, lm_hk) in channel.iter().zip(&lm_h) {
                    let t1 = lie(&mut g, lf_h, ck)?;
                    let t2 = lie(&mut g, *lm_hk, &f)?;
                    let t3 = g.mul(k12, *lm_hk);
                    let s = g.add(t1, t2);
                    c.push(g.add(s, t3));
                    for cq in &channel {
                        q.push(lie(&mut g, *lm_hk, cq)?);
                    }
                }
                for gj in &gain {
                    for lm_hk in &lm_h {
                        coupling.push(lie(&mut g, *lm_hk, gj)?);
                    }
                }
            }
            outputs.extend([h, lf_h]);
            outputs.extend(&lm_h);
            outputs.extend(&lg_h);
            outputs.append(&mut a);
            outputs.push(psi_x);
            outputs.append(&mut c);
            outputs.append(&mut q);
            outputs.append(&mut coupling);
        }
        debug_assert_eq!(outputs.len(), barriers.len() * RowsTape::per_barrier(m, l));
        Ok(RowsGraph {
            graph: g,
            f,
            gain,
            outputs,
        })
    }
}

impl RowsTape {
    /// Registers of the tape.
    pub fn len(&self) -> usize {
        self.code.tape().len()
    }

    pub fn is_empty(&self) -> bool {
        self.code.tape().is_empty()
    }

    /// Whether the rows run as machine code on this host (else interpreted).
    pub fn is_native(&self) -> bool {
        self.code.is_native()
    }

    /// Hands `visit` each barrier's outputs, read by `out(k)` from one run of the tape.
    fn pieces<S: Scalar>(
        &self,
        barriers: usize,
        out: impl Fn(usize) -> S,
        mut visit: impl FnMut(usize, &Pieces<S>),
    ) {
        let (m, l) = (self.m, self.l);
        let per = Self::per_barrier(m, l);
        for i in 0..barriers {
            let mut at = i * per;
            let mut next = || {
                at += 1;
                out(at - 1)
            };
            let zero = S::constant(0.0);
            let mut p = Pieces {
                h: next(),
                lf_h: next(),
                lm_h: [zero; MAX_DISTURBANCES],
                lg_h: [zero; MAX_INPUTS],
                a: [zero; MAX_INPUTS],
                psi_x: zero,
                p_lin: [zero; MAX_DISTURBANCES],
                p_quad: [[zero; MAX_DISTURBANCES]; MAX_DISTURBANCES],
                coupling: [zero; MAX_INPUTS * MAX_DISTURBANCES],
            };
            p.lm_h[..l].iter_mut().for_each(|v| *v = next());
            p.lg_h[..m].iter_mut().for_each(|v| *v = next());
            p.a[..m].iter_mut().for_each(|v| *v = next());
            p.psi_x = next();
            p.p_lin[..l].iter_mut().for_each(|v| *v = next());
            for k in 0..l {
                p.p_quad[k][..l].iter_mut().for_each(|v| *v = next());
            }
            p.coupling[..m * l].iter_mut().for_each(|v| *v = next());
            visit(i, &p);
        }
    }

    /// Hands `visit` the row of every barrier at `x`, in order.
    pub fn rows(&self, barriers: &[Barrier], x: &[f64], mut visit: impl FnMut(usize, &RobustRow)) {
        let (m, l) = (self.m, self.l);
        self.code.with_outputs(x, |out| {
            self.pieces(
                barriers.len(),
                |k| out[k],
                |i, p| {
                    let b = &barriers[i];
                    let row = RobustRow {
                        relative_degree: b.relative_degree,
                        gains: b.gains,
                        m,
                        l,
                        h: p.h,
                        lf_h: p.lf_h,
                        lm_h: p.lm_h,
                        lg_h: p.lg_h,
                        lg_lf_h: p.a,
                        psi_x: p.psi_x,
                        p_lin: p.p_lin,
                        p_quad: p.p_quad,
                        coupling: p.coupling[..m * l].iter().fold(0.0, |c, v| c.max(v.abs())),
                        rate_term: if b.relative_degree == 2 {
                            rate_term(&p.lm_h, &self.rate_bound, l)
                        } else {
                            0.0
                        },
                    };
                    visit(i, &row);
                },
            )
        })
    }

    /// Enclosures of every barrier's row over the box `x` (one interval per state):
    /// `visit(i, e)` with `e` holding `h`, `Lf h`, `LM h`, `a`, `Psi` and the coefficients
    /// of `P`, each containing its value at every state of the box.
    pub fn enclose(
        &self,
        barriers: &[Barrier],
        x: &[Interval],
        mut visit: impl FnMut(usize, &RowEnclosure),
    ) {
        let (m, l) = (self.m, self.l);
        self.code.tape().with_outputs(x, |out| {
            self.pieces(
                barriers.len(),
                |k| out.get(k),
                |i, p| {
                    let b = &barriers[i];
                    let e = RowEnclosure {
                        relative_degree: b.relative_degree,
                        gains: b.gains,
                        m,
                        l,
                        h: p.h,
                        lf_h: p.lf_h,
                        lm_h: p.lm_h,
                        lg_h: p.lg_h,
                        a: p.a,
                        psi_x: p.psi_x,
                        p_lin: p.p_lin,
                        p_quad: p.p_quad,
                        coupling: p.coupling,
                        rate_bound: self.rate_bound,
                    };
                    visit(i, &e);
                },
            )
        })
    }

    /// The rows as constraints `a . u >= b` (see [`Barrier::constraint`]), into `set`:
    /// read straight off the tape's outputs (only what a constraint needs).
    pub fn constraints(
        &self,
        barriers: &[Barrier],
        x: &[f64],
        w_box: &BoxSet,
        robust: bool,
        set: &mut RowSet,
    ) {
        let (m, l) = (self.m, self.l);
        let per = Self::per_barrier(m, l);
        let Offsets {
            lm: lm_at,
            a: a_at,
            psi: psi_at,
            c: c_at,
            q: q_at,
        } = Self::offsets(m, l);
        set.len = barriers.len();
        self.code.with_outputs(x, |out| {
            for (i, (b, pieces)) in barriers.iter().zip(out.chunks_exact(per)).enumerate() {
                let o = |k: usize| pieces[k];
                let mut a = [0.0; MAX_INPUTS];
                for (j, aj) in a[..m].iter_mut().enumerate() {
                    *aj = o(a_at + j);
                }
                let p = if !robust {
                    0.0
                } else if self.separable[i] {
                    // Each channel's own minimum, read off the outputs.
                    let mut p = 0.0;
                    for k in 0..l {
                        let (c, q) = (o(c_at + k), o(q_at + k * l + k));
                        let (lo, hi) = (w_box.lower[k], w_box.upper[k]);
                        p += match self.worst_w_scale[i][k] {
                            Some(scale) => {
                                let w = (c * scale).clamp(lo, hi);
                                c * w + q * w * w
                            }
                            None => minimize_interval_quadratic(c, q, lo, hi).1,
                        };
                    }
                    p
                } else {
                    let mut c = [0.0; MAX_DISTURBANCES];
                    let mut q = [[0.0; MAX_DISTURBANCES]; MAX_DISTURBANCES];
                    for k in 0..l {
                        c[k] = o(c_at + k);
                        for j in 0..l {
                            q[k][j] = o(q_at + k * l + j);
                        }
                    }
                    minimize_box_quadratic(&c, &q, w_box).1
                };
                let rate = if b.relative_degree == 2 {
                    (0..l)
                        .map(|k| self.rate_bound[k] * o(lm_at + k).abs())
                        .sum()
                } else {
                    0.0
                };
                set.rows[i] = Constraint {
                    a,
                    b: -o(psi_at) - p + rate,
                };
            }
        });
    }
}

/// `f` (n nodes) and the columns of `g` (m x n nodes) of a system, in `g`.
fn system_nodes(g: &mut Graph, dynamics: &Dynamics) -> (Vec<NodeId>, Vec<Vec<NodeId>>) {
    match dynamics {
        Dynamics::Expr(e) => {
            let (n, m) = (e.states.len(), e.inputs.len());
            let f = e.f.iter().map(|p| g.add_program(p)).collect();
            let gain = (0..m)
                .map(|j| (0..n).map(|i| g.add_program(&e.g[i * m + j])).collect())
                .collect();
            (f, gain)
        }
        Dynamics::Unicycle { speed } => {
            let (v, theta) = (g.constant(*speed), g.var(2));
            let (c, s) = (g.call1(Func1::Cos, theta), g.call1(Func1::Sin, theta));
            let (zero, one) = (g.constant(0.0), g.constant(1.0));
            (
                vec![g.mul(v, c), g.mul(v, s), zero],
                vec![vec![zero, zero, one]],
            )
        }
        Dynamics::DoubleIntegrator => {
            let (zero, one) = (g.constant(0.0), g.constant(1.0));
            (vec![g.var(1), zero], vec![vec![zero, one]])
        }
    }
}

/// `sum_k L_k |L_{M_k} h|`: with `w` varying at `|dw_k/dt| <= L_k`, the derivative of
/// `psi_1(x, w) = Lf h + L_M h . w + k1 h` gains `L_M h . dw/dt`, whose minimum over the
/// rates is minus this; it is separate from the worst `w` (the rate is free of `w`).
pub fn rate_term(
    lm_h: &[f64; MAX_DISTURBANCES],
    rate_bound: &[f64; MAX_DISTURBANCES],
    l: usize,
) -> f64 {
    (0..l).map(|k| rate_bound[k] * lm_h[k].abs()).sum()
}

/// See [`RowsTape::offsets`].
struct Offsets {
    lm: usize,
    a: usize,
    psi: usize,
    c: usize,
    q: usize,
}

/// One barrier's outputs of the rows tape, in its order.
struct Pieces<S> {
    h: S,
    lf_h: S,
    lm_h: [S; MAX_DISTURBANCES],
    lg_h: [S; MAX_INPUTS],
    a: [S; MAX_INPUTS],
    psi_x: S,
    p_lin: [S; MAX_DISTURBANCES],
    p_quad: [[S; MAX_DISTURBANCES]; MAX_DISTURBANCES],
    /// `L_{g_j} L_{M_k} h`, `j`-major.
    coupling: [S; MAX_INPUTS * MAX_DISTURBANCES],
}

/// A robust row's pieces over a box of states ([`RowsTape::enclose`]).
#[derive(Clone, Debug)]
pub struct RowEnclosure {
    pub relative_degree: usize,
    pub gains: [f64; 2],
    pub m: usize,
    pub l: usize,
    pub h: Interval,
    pub lf_h: Interval,
    pub lm_h: [Interval; MAX_DISTURBANCES],
    /// `Lg h`: identically zero over the box for a barrier of relative degree 2.
    pub lg_h: [Interval; MAX_INPUTS],
    pub a: [Interval; MAX_INPUTS],
    pub psi_x: Interval,
    pub p_lin: [Interval; MAX_DISTURBANCES],
    pub p_quad: [[Interval; MAX_DISTURBANCES]; MAX_DISTURBANCES],
    /// `L_{g_j} L_{M_k} h`, `j`-major: identically zero for the row to be the row.
    pub coupling: [Interval; MAX_INPUTS * MAX_DISTURBANCES],
    pub rate_bound: [f64; MAX_DISTURBANCES],
}

impl RowEnclosure {
    /// The pieces `a`, `Psi`, `c`, `Q` and `LM h` tightened by their mean-value forms
    /// over the box `X`: `p(x) in p(mid) + sum_i (dp/dx_i)(X) (X_i - mid_i)`, with
    /// `p(mid)` from `centre` (the enclosure at the point `mid`, which lies in `X`),
    /// `offsets` the intervals `X_i - mid_i` and the gradients over the box in
    /// `gradient` (axis-major, [`crate::row_gradients::RowGradients::over`]), each met
    /// with the piece's own enclosure. The form needs each piece continuous on the box
    /// with its symbolic gradient there; a box where a gradient may be infinite or NaN
    /// keeps its own enclosure.
    pub fn tighten_centred(
        &mut self,
        centre: &RowEnclosure,
        offsets: &[Interval],
        gradient: &[Interval],
    ) {
        let (m, l) = (self.m, self.l);
        let per_axis = m + 1 + l + l * l + l;
        let form = |p: usize, at_mid: Interval| {
            let mut v = at_mid;
            for (i, d) in offsets.iter().enumerate() {
                v = v.add(gradient[i * per_axis + p].mul(*d));
            }
            v
        };
        for j in 0..m {
            self.a[j] = self.a[j].tightened_by(form(j, centre.a[j]));
        }
        self.psi_x = self.psi_x.tightened_by(form(m, centre.psi_x));
        for k in 0..l {
            self.p_lin[k] = self.p_lin[k].tightened_by(form(m + 1 + k, centre.p_lin[k]));
            for q in 0..l {
                self.p_quad[k][q] = self.p_quad[k][q]
                    .tightened_by(form(m + 1 + l + k * l + q, centre.p_quad[k][q]));
            }
            self.lm_h[k] = self.lm_h[k].tightened_by(form(m + 1 + l + l * l + k, centre.lm_h[k]));
        }
    }

    /// Whether some piece may be NaN somewhere in the box: then nothing about the box
    /// is proven (not verified, not dropped, not cleared, not proven infeasible).
    pub fn may_be_nan(&self) -> bool {
        let (m, l) = (self.m, self.l);
        self.h.is_nan()
            || self.lf_h.is_nan()
            || self.psi_x.is_nan()
            || self.lm_h[..l].iter().any(Interval::is_nan)
            || self.lg_h[..m].iter().any(Interval::is_nan)
            || self.a[..m].iter().any(Interval::is_nan)
            || self.p_lin[..l].iter().any(Interval::is_nan)
            || self.p_quad[..l]
                .iter()
                .any(|r| r[..l].iter().any(Interval::is_nan))
            || self.coupling[..m * l].iter().any(Interval::is_nan)
    }

    /// The structural hypotheses of the row, proven over the box: for relative degree
    /// 2, `Lg h` and `L_g L_M h` are exactly `{0}` (the input does not reach `psi_1`,
    /// and `u` and `w` do not multiply in `psi_2`). A point sample of them proves
    /// nothing about the box; their enclosures do.
    pub fn structure_holds(&self) -> bool {
        let zero = |v: &Interval| v.lo == 0.0 && v.hi == 0.0;
        self.relative_degree != 2
            || (self.lg_h[..self.m].iter().all(zero)
                && self.coupling[..self.m * self.l].iter().all(zero))
    }

    /// `psi_1(x, w)` over the box and every `w` in `W` (relative degree 2; `h` for
    /// relative degree 1, whose `psi_0 = h` is free of `w`).
    pub fn psi_1(&self, w_box: &BoxSet) -> Interval {
        if self.relative_degree != 2 {
            return self.h;
        }
        let mut v = self.lf_h.add(self.h.mul(Interval::point(self.gains[0])));
        for k in 0..self.l {
            v = v.add(self.lm_h[k].mul(Interval::new(w_box.lower[k], w_box.upper[k])));
        }
        v
    }

    /// A lower bound over the box of `d psi_1 / dt` along `x' = f + g u + M w` with
    /// `u` in the boxes `u`, `w` in `W` and `|w_k'| <= L_k`: `psi_2 - alpha_2(psi_1)`,
    /// with `psi_2 = a . u + Psi + P(x, w) + L_M h . w'` (relative degree 2; for
    /// relative degree 1 the row itself is `dh/dt + k1 h`, so `dh/dt = row - k1 h`).
    pub fn psi_1_rate_lower(&self, u: &[Interval], w_box: &BoxSet) -> f64 {
        let w: Vec<Interval> = (0..self.l)
            .map(|k| Interval::new(w_box.lower[k], w_box.upper[k]))
            .collect();
        let mut v = self.psi_x.add(self.disturbance_at(&w));
        for j in 0..self.m {
            v = v.add(self.a[j].mul(u[j]));
        }
        let last_gain = if self.relative_degree == 2 {
            self.gains[1]
        } else {
            self.gains[0]
        };
        v.sub(Interval::point(last_gain).mul(self.psi_1(w_box))).lo
    }
    /// A lower bound, over the box, of `min_{w in W} P(x, w) - sum_k L_k |L_{M_k} h|`:
    /// `P` by interval arithmetic over `W` (sound, not tight).
    pub fn worst_disturbance_lower(&self, w_box: &BoxSet) -> f64 {
        let w: Vec<Interval> = (0..self.l)
            .map(|k| Interval::new(w_box.lower[k], w_box.upper[k]))
            .collect();
        self.disturbance_at(&w).lo
    }

    /// A lower bound, over the box, of the row at a control in the boxes `u`:
    /// `a(x) . u + Psi(x) + min_W P(x, w) - rate term`.
    pub fn row_lower(&self, u: &[Interval], w_box: &BoxSet) -> f64 {
        let mut v = self.psi_x;
        for j in 0..self.m {
            v = v.add(self.a[j].mul(u[j]));
        }
        let lower = v.lo + self.worst_disturbance_lower(w_box);
        // One more rounding step, downward, for the sum of the two bounds.
        lower.next_down()
    }

    /// [`RowEnclosure::row_lower`] with `a(x) . u` bounded below by `au_lower` (a joint
    /// bound over the box, [`crate::nn::Mlp::linear_form_lower`]).
    pub fn row_lower_given(&self, au_lower: f64, w_box: &BoxSet) -> f64 {
        let v = self.psi_x.add(Interval::point(au_lower));
        (v.lo + self.worst_disturbance_lower(w_box)).next_down()
    }

    /// An upper bound over the box of `min(h, max_{w in W} psi_1)`
    /// ([`RobustRow::union_set_margin`]): below zero, the whole box lies outside every
    /// `C_1 n C_2(w)`, and no trajectory the theorem speaks of passes through it.
    pub fn union_set_margin_upper(&self, w_box: &BoxSet) -> f64 {
        if self.h.is_nan() {
            return f64::NAN;
        }
        let mut upper = self.h.hi;
        if self.relative_degree == 2 {
            // psi_1 over the box and every w in W, whose upper end bounds max_W psi_1.
            let mut v = self.lf_h.add(self.h.mul(Interval::point(self.gains[0])));
            for k in 0..self.l {
                let w = Interval::new(w_box.lower[k], w_box.upper[k]);
                v = v.add(self.lm_h[k].mul(w));
            }
            if v.is_nan() {
                return f64::NAN;
            }
            upper = upper.min(v.hi);
        }
        upper
    }

    /// An upper bound over the box of `Psi(x) + min_{w in W} P(x, w) - rate term`:
    /// `min_W P(x, .) <= P(x, w0)` for each fixed `w0`, so the least upper bound of
    /// `P(x, w0)` over the centre and the vertices of `W` serves.
    pub fn drift_upper(&self, w_box: &BoxSet) -> f64 {
        let l = self.l;
        let mut best = f64::INFINITY;
        // Vertex `v` takes `w_k` low or high by bit `k`; `2^l` is the centre.
        for v in 0..=(1usize << l) {
            let w: Vec<Interval> = (0..l)
                .map(|k| {
                    let (lo, hi) = (w_box.lower[k], w_box.upper[k]);
                    if v == 1 << l {
                        Interval::point(0.5 * (lo + hi))
                    } else if v >> k & 1 == 1 {
                        Interval::point(hi)
                    } else {
                        Interval::point(lo)
                    }
                })
                .collect();
            best = best.min(self.disturbance_at(&w).hi);
        }
        self.psi_x.add(Interval::point(best)).hi.next_up()
    }

    /// `Psi(x) + min_W P - rate term` over the box: `[lower bound, upper bound]`.
    pub fn drift(&self, w_box: &BoxSet) -> Interval {
        let lo = self.psi_x.lo + self.worst_disturbance_lower(w_box);
        Interval::new(lo.next_down(), self.drift_upper(w_box))
    }

    /// `P(x, w) - rate term` over the box, with `w` in the intervals `w`.
    fn disturbance_at(&self, w: &[Interval]) -> Interval {
        let mut p = Interval::point(0.0);
        for k in 0..self.l {
            p = p.add(self.p_lin[k].mul(w[k]));
            for q in 0..self.l {
                let ww = if k == q { w[k].powi(2) } else { w[k].mul(w[q]) };
                p = p.add(self.p_quad[k][q].mul(ww));
            }
        }
        if self.relative_degree == 2 {
            for k in 0..self.l {
                p = p.sub(self.lm_h[k].abs().mul(Interval::point(self.rate_bound[k])));
            }
        }
        p
    }
}

/// `h` of a shape as a node of `g`.
fn shape_node(g: &mut Graph, shape: &Shape, n: usize) -> NodeId {
    match shape {
        Shape::Circle {
            states,
            center,
            radius_sq,
        } => {
            let mut acc = g.constant(-radius_sq);
            for (s, c) in states.iter().zip(center) {
                let (x, c) = (g.var(*s), g.constant(*c));
                let d = g.sub(x, c);
                let d2 = g.powi(d, 2);
                acc = g.add(acc, d2);
            }
            acc
        }
        Shape::HalfSpace { normal, offset } => {
            let mut acc = g.constant(-offset);
            for (i, a) in normal.iter().enumerate().take(n) {
                let (x, a) = (g.var(i), g.constant(*a));
                let t = g.mul(a, x);
                acc = g.add(acc, t);
            }
            acc
        }
        Shape::Expr {
            program, margin, ..
        } => {
            let p = g.add_program(program);
            let m = g.constant(*margin);
            g.sub(p, m)
        }
    }
}

/// Exact minimum of `c . w + w' Q w` over a box, `Q` symmetric and possibly
/// indefinite. One dimension: the clamped stationary point when convex, else the
/// better vertex. More: the minimum lies at a stationary point of the relative
/// interior of some face, so every face (each coordinate at its lower bound, its
/// upper bound or free; `3^l` of them, `l <= 4`) is tried.
pub fn minimize_box_quadratic(
    c: &[f64; MAX_DISTURBANCES],
    q: &[[f64; MAX_DISTURBANCES]; MAX_DISTURBANCES],
    w_box: &BoxSet,
) -> ([f64; MAX_DISTURBANCES], f64) {
    let l = w_box.dim;
    let eval = |w: &[f64; MAX_DISTURBANCES]| -> f64 {
        let mut p = 0.0;
        for k in 0..l {
            p += c[k] * w[k];
            for j in 0..l {
                p += w[k] * q[k][j] * w[j];
            }
        }
        p
    };
    let mut best = [0.0; MAX_DISTURBANCES];
    if l == 0 {
        return (best, 0.0);
    }
    // No coupling between the disturbances (`Q` diagonal, as when each `w_k` moves
    // its own state): the minimum is each coordinate's own, in `O(l)`.
    let separable = (0..l).all(|k| (0..l).all(|j| j == k || q[k][j] + q[j][k] == 0.0));
    if separable {
        let mut p = 0.0;
        for k in 0..l {
            let (w, pk) =
                minimize_interval_quadratic(c[k], q[k][k], w_box.lower[k], w_box.upper[k]);
            best[k] = w;
            p += pk;
        }
        return (best, p);
    }
    let mut best_p = f64::INFINITY;
    let faces = 3usize.pow(l as u32);
    for face in 0..faces {
        // role[k]: 0 = at lower, 1 = at upper, 2 = free
        let mut role = [0u8; MAX_DISTURBANCES];
        let mut code = face;
        let mut free = [0usize; MAX_DISTURBANCES];
        let mut nf = 0;
        let mut w = [0.0; MAX_DISTURBANCES];
        for k in 0..l {
            role[k] = (code % 3) as u8;
            code /= 3;
            match role[k] {
                0 => w[k] = w_box.lower[k],
                1 => w[k] = w_box.upper[k],
                _ => {
                    free[nf] = k;
                    nf += 1;
                }
            }
        }
        if nf > 0 {
            // Q_ff w_f = -(c_f / 2 + Q_fb w_b), by Gaussian elimination with pivoting.
            let mut a = [[0.0; MAX_DISTURBANCES + 1]; MAX_DISTURBANCES];
            for (r, &kr) in free[..nf].iter().enumerate() {
                for (s, &ks) in free[..nf].iter().enumerate() {
                    a[r][s] = 0.5 * (q[kr][ks] + q[ks][kr]);
                }
                let mut rhs = -0.5 * c[kr];
                for k in 0..l {
                    if role[k] != 2 {
                        rhs -= 0.5 * (q[kr][k] + q[k][kr]) * w[k];
                    }
                }
                a[r][nf] = rhs;
            }
            match solve_small(&mut a, nf) {
                Some(sol) => {
                    let mut inside = true;
                    for (r, &k) in free[..nf].iter().enumerate() {
                        w[k] = sol[r];
                        inside &= w_box.lower[k] <= sol[r] && sol[r] <= w_box.upper[k];
                    }
                    if !inside {
                        continue;
                    }
                }
                // Singular on this face: its minimum is on a smaller face.
                None => continue,
            }
        }
        let p = eval(&w);
        if p < best_p {
            best_p = p;
            best = w;
        }
    }
    (best, best_p)
}

/// `1 / v` when it is exact (`v` a positive power of two, its reciprocal normal):
/// then `c * (1 / v)` and `c / v` round the same real number, to the same bits.
fn exact_reciprocal(v: f64) -> Option<f64> {
    let r = 1.0 / v;
    (v > 0.0 && v.is_normal() && r.is_normal() && v.to_bits() & ((1 << 52) - 1) == 0).then_some(r)
}

/// The one-channel case, `min c w + q w^2` over `[lo, hi]`: the clamped stationary
/// point when convex, else the better end. Returns `(w_opt, P(w_opt))`.
pub fn minimize_interval_quadratic(c: f64, q: f64, lo: f64, hi: f64) -> (f64, f64) {
    let at = |w: f64| c * w + q * w * w;
    let w = if q > 0.0 {
        (-c / (2.0 * q)).clamp(lo, hi)
    } else if at(lo) <= at(hi) {
        lo
    } else {
        hi
    };
    (w, at(w))
}

/// Solves the `n x n` system in `a[..n][..n] x = a[..n][n]`; `None` when singular.
fn solve_small(
    a: &mut [[f64; MAX_DISTURBANCES + 1]; MAX_DISTURBANCES],
    n: usize,
) -> Option<[f64; MAX_DISTURBANCES]> {
    for col in 0..n {
        let piv = (col..n).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, piv);
        for r in 0..n {
            if r != col {
                let f = a[r][col] / a[col][col];
                for s in col..=n {
                    a[r][s] -= f * a[col][s];
                }
            }
        }
    }
    let mut x = [0.0; MAX_DISTURBANCES];
    for i in 0..n {
        x[i] = a[i][n] / a[i][i];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    // The worst `w` as a product has the quotient's bits wherever the reciprocal is
    // taken, subnormal and huge `c` included; other divisors get none.
    #[test]
    fn an_exact_reciprocal_gives_the_quotients_bits() {
        let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(5);
        for e in [-1000, -60, -3, -1, 0, 1, 3, 8, 60, 1000] {
            let v = 2f64.powi(e);
            let r = exact_reciprocal(v).expect("a power of two");
            for _ in 0..20_000 {
                let c = rng.random_range(-1.0..1.0) * 2f64.powi(rng.random_range(-1074..1023));
                assert_eq!((-c / v).to_bits(), (c * -r).to_bits(), "{c:e} / {v:e}");
            }
        }
        for v in [
            3.0,
            0.1,
            -4.0,
            0.0,
            f64::INFINITY,
            f64::NAN,
            5e-324,
            2f64.powi(1023),
        ] {
            assert_eq!(exact_reciprocal(v), None, "{v:e}");
        }
    }
}
