//! The expert (the paper's eq. uni-QP):
//!
//! ```text
//! min_u |u - u_ref(x)|^2   s.t.   Lg Lf^{m-1} h_i . u >= -Psi_i(x) - P_i(x, w_opt,i)   for all i,
//!                                 u in U
//! ```
//!
//! solved exactly in closed form for one input ([`solve_exact`]), exactly by
//! active-set enumeration for several ([`solve_exact_inputs`]), or by Clarabel
//! ([`ClarabelQp`]). When the rows admit no `u`, they solve the same slack-relaxed
//! problem `min |u - u_ref|^2 + RHO sum s_i^2`, `a_i . u + s_i >= b_i`, `s >= 0`,
//! `u in U`, and say so (`relaxed`); nothing panics.

use crate::barrier::RowSet;
use crate::limits::*;
use crate::system::BoxSet;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT,
    SolverStatus,
};

/// Weight of the squared slacks in the relaxed problem.
pub const RHO: f64 = 1e6;
/// A coefficient below this is taken as zero by the exact solver.
const ZERO_GAIN: f64 = 1e-12;

/// How the expert's problem was solved.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum QpStatus {
    /// Every robust row and `U` hold.
    #[default]
    Solved,
    /// The rows admit no `u`; the slack-relaxed problem was solved.
    Relaxed,
    /// Not even the relaxed problem was solved (solver failure).
    Infeasible,
}

impl QpStatus {
    pub const ALL: [QpStatus; 3] = [QpStatus::Solved, QpStatus::Relaxed, QpStatus::Infeasible];

    pub fn as_str(&self) -> &'static str {
        match self {
            QpStatus::Solved => "solved",
            QpStatus::Relaxed => "relaxed",
            QpStatus::Infeasible => "infeasible",
        }
    }

    /// The status [`QpStatus::as_str`] names (`None`: no status has that name).
    pub fn from_name(name: &str) -> Option<QpStatus> {
        QpStatus::ALL.into_iter().find(|s| s.as_str() == name)
    }
}

/// Closed-form solution for one input: the rows are bounds on `u`, so the QP is a
/// clamp of `u_ref` to their intersection with `U` ([`safe_window`]). Allocation-free.
pub fn solve_exact(u_ref: f64, rows: &RowSet, u_box: Option<&BoxSet>) -> (f64, QpStatus) {
    if let Some((lo, hi)) = safe_window(rows, u_box) {
        return (u_ref.clamp(lo, hi), QpStatus::Solved);
    }
    let (box_lo, box_hi) = u_box.map_or((f64::NEG_INFINITY, f64::INFINITY), |b| {
        (b.lower[0], b.upper[0])
    });
    let u = relaxed_1d(u_ref, rows).clamp(box_lo, box_hi);
    if u.is_finite() {
        (u, QpStatus::Relaxed)
    } else {
        (u_ref.clamp(box_lo, box_hi), QpStatus::Infeasible)
    }
}

/// The controls of one input that meet every row and lie in `U`: the interval
/// `[lo, hi]` (a side may be infinite), or `None` when no control does. Each row
/// `a u >= b` bounds `u` from one side, by `b / a`.
pub fn safe_window(rows: &RowSet, u_box: Option<&BoxSet>) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = u_box.map_or((f64::NEG_INFINITY, f64::INFINITY), |b| {
        (b.lower[0], b.upper[0])
    });
    for c in rows.rows() {
        let a = c.a[0];
        if a > ZERO_GAIN {
            lo = lo.max(c.b / a);
        } else if a < -ZERO_GAIN {
            hi = hi.min(c.b / a);
        } else if c.b > 0.0 {
            return None;
        }
    }
    (lo <= hi).then_some((lo, hi))
}

/// Whether some `u` in `U` meets every row: the expert's problem is then solved, not
/// relaxed. Where it is not, no controller meets the robust CBF condition.
pub fn admits_control(rows: &RowSet, u_box: Option<&BoxSet>, m: usize) -> bool {
    if m == 1 {
        return safe_window(rows, u_box).is_some();
    }
    let mut u = [0.0; MAX_INPUTS];
    solve_exact_inputs(&[0.0; MAX_INPUTS][..m], rows, u_box, &mut u[..m]).is_some()
}

/// Most constraints [`solve_exact_inputs`] enumerates: the rows and both faces of `U`
/// per input.
const MAX_ACTIVE_CANDIDATES: usize = MAX_BARRIERS + 2 * MAX_INPUTS;

/// The exact solution for `m` inputs (up to [`MAX_INPUTS`]): the QP's optimum is its
/// unique KKT point, and at it some set `S` of at most `m` linearly independent
/// constraints (rows, faces of `U`) is active with `u = u_ref + A_S' nu`,
/// `nu = (A_S A_S')^{-1} (b_S - A_S u_ref) >= 0`, every other constraint satisfied.
/// The sets are tried smallest first, each a `|S| x |S|` solve, skipping those with no
/// constraint that `u_ref` violates (the optimum's set always has one); the first that
/// passes is certified optimal by those conditions. Allocation-free. `None` when no set
/// passes: the rows admit no `u` in `U`, and the relaxed problem is Clarabel's.
pub fn solve_exact_inputs(
    u_ref: &[f64],
    rows: &RowSet,
    u_box: Option<&BoxSet>,
    u: &mut [f64],
) -> Option<QpStatus> {
    let m = u_ref.len();
    debug_assert!(m <= MAX_INPUTS);
    // Every constraint as `a . u >= b`: the rows, then `u_j >= lo_j` and `-u_j >= -hi_j`.
    let mut a = [[0.0; MAX_INPUTS]; MAX_ACTIVE_CANDIDATES];
    let mut b = [0.0; MAX_ACTIVE_CANDIDATES];
    let mut k = 0;
    for c in rows.rows() {
        a[k][..m].copy_from_slice(&c.a[..m]);
        b[k] = c.b;
        k += 1;
    }
    if let Some(bx) = u_box {
        for j in 0..m {
            for (sign, bound) in [(1.0, bx.lower[j]), (-1.0, -bx.upper[j])] {
                if bound.is_finite() {
                    a[k] = [0.0; MAX_INPUTS];
                    a[k][j] = sign;
                    b[k] = bound;
                    k += 1;
                }
            }
        }
    }
    let tol = |bi: f64| 1e-9 * (1.0 + bi.abs());
    // At the optimum `u = u_ref + A_S' nu` with `nu > 0` on `S`, so
    // `sum_S nu_i (a_i . u_ref - b_i) = -|A_S' nu|^2 < 0`: some member of `S` is
    // violated by `u_ref`. Sets without one are skipped unsolved.
    let mut violated = [false; MAX_ACTIVE_CANDIDATES];
    for i in 0..k {
        let au: f64 = (0..m).map(|j| a[i][j] * u_ref[j]).sum();
        violated[i] = au < b[i];
    }
    let mut set = [0usize; MAX_INPUTS];
    for size in 0..=m.min(k) {
        // Subsets of `0..k` of this size, in lexicographic order.
        for (i, s) in set.iter_mut().enumerate().take(size) {
            *s = i;
        }
        loop {
            let worth_solving = size == 0 || set[..size].iter().any(|i| violated[*i]);
            if let Some(candidate) = worth_solving
                .then(|| kkt_point(u_ref, &a, &b, &set[..size], m))
                .flatten()
            {
                let feasible = (0..k).all(|i| {
                    let au: f64 = (0..m).map(|j| a[i][j] * candidate[j]).sum();
                    au >= b[i] - tol(b[i])
                });
                if feasible {
                    u[..m].copy_from_slice(&candidate[..m]);
                    // On a face of `U` up to rounding: onto it exactly.
                    if let Some(bx) = u_box {
                        bx.clamp(&mut u[..m]);
                    }
                    return Some(QpStatus::Solved);
                }
            }
            if !next_subset(&mut set[..size], k) {
                break;
            }
        }
    }
    None
}

/// The point `u_ref + A_S' nu` on the constraints `S`, if `A_S A_S'` is regular and
/// every multiplier `nu` is nonnegative.
fn kkt_point(
    u_ref: &[f64],
    a: &[[f64; MAX_INPUTS]; MAX_ACTIVE_CANDIDATES],
    b: &[f64; MAX_ACTIVE_CANDIDATES],
    set: &[usize],
    m: usize,
) -> Option<[f64; MAX_INPUTS]> {
    let s = set.len();
    let mut u = [0.0; MAX_INPUTS];
    u[..m].copy_from_slice(&u_ref[..m]);
    if s == 0 {
        return Some(u);
    }
    // (A_S A_S') nu = b_S - A_S u_ref, Gaussian elimination with partial pivoting.
    let mut g = [[0.0; MAX_INPUTS + 1]; MAX_INPUTS];
    for (r, &i) in set.iter().enumerate() {
        for (c, &l) in set.iter().enumerate() {
            g[r][c] = (0..m).map(|j| a[i][j] * a[l][j]).sum();
        }
        g[r][s] = b[i] - (0..m).map(|j| a[i][j] * u_ref[j]).sum::<f64>();
    }
    let scale = (0..s).map(|r| g[r][r].abs()).fold(0.0, f64::max);
    for col in 0..s {
        let piv = (col..s).max_by(|&p, &q| g[p][col].abs().total_cmp(&g[q][col].abs()))?;
        if g[piv][col].abs() <= 1e-12 * scale.max(1e-300) {
            return None;
        }
        g.swap(col, piv);
        for r in 0..s {
            if r != col {
                let f = g[r][col] / g[col][col];
                for c in col..=s {
                    g[r][c] -= f * g[col][c];
                }
            }
        }
    }
    for r in 0..s {
        let nu = g[r][s] / g[r][r];
        // A negative multiplier (or NaN) means this face is not the optimum's.
        if nu.is_nan() || nu < -1e-12 {
            return None;
        }
        for j in 0..m {
            u[j] += nu * a[set[r]][j];
        }
    }
    Some(u)
}

/// The next `set.len()`-subset of `0..k` in lexicographic order; false after the last.
fn next_subset(set: &mut [usize], k: usize) -> bool {
    let s = set.len();
    for i in (0..s).rev() {
        if set[i] < k - s + i {
            set[i] += 1;
            for j in i + 1..s {
                set[j] = set[j - 1] + 1;
            }
            return true;
        }
    }
    false
}

/// Minimizer of the convex, C1, piecewise-quadratic
/// `F(u) = (u - r)^2 + RHO sum_i max(0, b_i - a_i u)^2`: on each interval between the
/// rows' breakpoints `b_i / a_i` the active set is fixed and `F' = 0` is linear.
fn relaxed_1d(r: f64, rows: &RowSet) -> f64 {
    let mut bp = [0.0; MAX_BARRIERS];
    let mut nb = 0;
    for c in rows.rows() {
        if c.a[0].abs() > ZERO_GAIN {
            bp[nb] = c.b / c.a[0];
            nb += 1;
        }
    }
    bp[..nb].sort_unstable_by(f64::total_cmp);
    for k in 0..=nb {
        let left = if k == 0 { f64::NEG_INFINITY } else { bp[k - 1] };
        let right = if k == nb { f64::INFINITY } else { bp[k] };
        let probe = match (left.is_finite(), right.is_finite()) {
            (true, true) => 0.5 * (left + right),
            (false, true) => right - 1.0,
            (true, false) => left + 1.0,
            (false, false) => 0.0,
        };
        let (mut num, mut den) = (r, 1.0);
        for c in rows.rows() {
            let a = c.a[0];
            if a.abs() > ZERO_GAIN && c.b - a * probe > 0.0 {
                num += RHO * a * c.b;
                den += RHO * a * a;
            }
        }
        let u = num / den;
        if u >= left && u <= right {
            return u;
        }
    }
    r
}

/// The expert QP by Clarabel, for any number of inputs.
pub struct ClarabelQp {
    /// Tried in order until one converges: on some of these tiny, badly scaled
    /// problems Clarabel's iterates cycle to MaxIterations (seen: period 4), and
    /// which setting avoids it differs from problem to problem.
    ladder: Vec<DefaultSettings<f64>>,
}

impl Default for ClarabelQp {
    fn default() -> Self {
        Self::new()
    }
}

impl ClarabelQp {
    pub fn new() -> Self {
        let base = || {
            let mut b = DefaultSettingsBuilder::default();
            b.verbose(false);
            b
        };
        let ladder = vec![
            base().build(),
            base().equilibrate_enable(false).build(),
            base().max_step_fraction(0.9).build(),
        ]
        .into_iter()
        .map(|s| s.expect("static Clarabel settings are valid"))
        .collect();
        ClarabelQp { ladder }
    }

    /// Solves the QP; on primal infeasibility, the relaxed problem.
    pub fn solve(
        &self,
        u_ref: &[f64],
        rows: &RowSet,
        u_box: Option<&BoxSet>,
        u: &mut [f64],
    ) -> QpStatus {
        match self.solve_once(u_ref, rows, u_box, false, u) {
            Some(SolverStatus::Solved | SolverStatus::AlmostSolved) => QpStatus::Solved,
            _ => match self.solve_once(u_ref, rows, u_box, true, u) {
                Some(SolverStatus::Solved | SolverStatus::AlmostSolved) => QpStatus::Relaxed,
                _ => {
                    u.copy_from_slice(u_ref);
                    if let Some(b) = u_box {
                        b.clamp(u);
                    }
                    QpStatus::Infeasible
                }
            },
        }
    }

    /// Variables `[u; s]` (`s` only when relaxed). Clarabel's form:
    /// `min 1/2 z'Pz + q'z` s.t. `A z + slack = b`, slack in the nonnegative cone.
    fn solve_once(
        &self,
        u_ref: &[f64],
        rows: &RowSet,
        u_box: Option<&BoxSet>,
        relaxed: bool,
        u: &mut [f64],
    ) -> Option<SolverStatus> {
        let m = u_ref.len();
        let k = rows.len;
        let nv = if relaxed { m + k } else { m };
        let mut p_diag = vec![2.0; m];
        if relaxed {
            p_diag.extend(std::iter::repeat_n(2.0 * RHO, k));
        }
        let p = CscMatrix::new(nv, nv, (0..=nv).collect(), (0..nv).collect(), p_diag);
        let mut q: Vec<f64> = u_ref.iter().map(|r| -2.0 * r).collect();
        q.resize(nv, 0.0);
        // Dense constraint rows, then to CSC.
        let mut dense: Vec<Vec<f64>> = Vec::new();
        let mut b = Vec::new();
        for (i, c) in rows.rows().iter().enumerate() {
            let mut r = vec![0.0; nv];
            for j in 0..m {
                r[j] = -c.a[j];
            }
            if relaxed {
                r[m + i] = -1.0;
            }
            dense.push(r);
            b.push(-c.b);
        }
        if relaxed {
            for i in 0..k {
                let mut r = vec![0.0; nv];
                r[m + i] = -1.0;
                dense.push(r);
                b.push(0.0);
            }
        }
        if let Some(bx) = u_box {
            for j in 0..m {
                let mut r = vec![0.0; nv];
                r[j] = 1.0;
                dense.push(r);
                b.push(bx.upper[j]);
                let mut r = vec![0.0; nv];
                r[j] = -1.0;
                dense.push(r);
                b.push(-bx.lower[j]);
            }
        }
        let nr = dense.len();
        let a = dense_to_csc(&dense, nr, nv);
        let cones = [NonnegativeConeT(nr)];
        let mut last = None;
        for settings in &self.ladder {
            let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings.clone()).ok()?;
            solver.solve();
            let status = solver.solution.status;
            let x = &solver.solution.x;
            if !relaxed && x.iter().all(|v| v.is_finite()) {
                if let Some(polished) = polish(u_ref, &dense, &b, x, &solver.solution.z) {
                    u.copy_from_slice(&polished);
                    return Some(SolverStatus::Solved);
                }
            }
            match status {
                SolverStatus::Solved | SolverStatus::AlmostSolved => {
                    u.copy_from_slice(&x[..m]);
                    return Some(SolverStatus::Solved);
                }
                SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                    return Some(status)
                }
                _ => last = Some(status),
            }
        }
        last
    }
}

/// Solution polishing (as in OSQP): guess the active set from Clarabel's iterate,
/// solve the equality-constrained problem `min |u - u_ref|^2, D u = b_D` exactly and
/// keep it only if it is feasible with nonnegative multipliers, i.e. a certified KKT
/// point. Interior point iterates stop near, not at, the optimum; this lands on it.
fn polish(u_ref: &[f64], rows: &[Vec<f64>], b: &[f64], x: &[f64], z: &[f64]) -> Option<Vec<f64>> {
    use nalgebra::{DMatrix, DVector};
    let m = u_ref.len();
    let active: Vec<usize> = (0..rows.len())
        .filter(|&i| {
            let slack = b[i] - rows[i].iter().zip(x).map(|(a, v)| a * v).sum::<f64>();
            z[i] > slack
        })
        .collect();
    let r = DVector::from_column_slice(u_ref);
    let u = if active.is_empty() {
        r.clone()
    } else {
        let d = DMatrix::from_fn(active.len(), m, |i, j| rows[active[i]][j]);
        let bd = DVector::from_iterator(active.len(), active.iter().map(|&i| b[i]));
        let ddt = &d * d.transpose();
        // mu = 2 (D D')^{-1} (D u_ref - b_D),  u = u_ref - D' mu / 2
        let mu = ddt.lu().solve(&(2.0 * (&d * &r - &bd)))?;
        if mu.iter().any(|v| !v.is_finite() || *v < -1e-9) {
            return None;
        }
        &r - d.transpose() * mu * 0.5
    };
    for (row, bi) in rows.iter().zip(b) {
        let au: f64 = row.iter().zip(u.iter()).map(|(a, v)| a * v).sum();
        if au > bi + 1e-9 * (1.0 + bi.abs()) {
            return None;
        }
    }
    Some(u.iter().copied().collect())
}

fn dense_to_csc(rows: &[Vec<f64>], nr: usize, nc: usize) -> CscMatrix<f64> {
    let mut colptr = vec![0];
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    for j in 0..nc {
        for (i, r) in rows.iter().enumerate() {
            if r[j] != 0.0 {
                rowval.push(i);
                nzval.push(r[j]);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(nr, nc, colptr, rowval, nzval)
}
