//! Control-affine systems with additive disturbance (the paper's eq. dist):
//! `x' = f(x) + g(x) u + M w`, `w` in a box `W`, `u` optionally in a box `U`.
//!
//! `f` and `g` are written once, generic over the scalar, so that the Lie
//! derivatives of [`crate::barrier`] can come from automatic differentiation
//! (`num-dual`); the hand-derived Jacobian of `f` (built-in systems) and the one
//! differentiated symbolically at load (systems in the file) are the fast paths,
//! held equal to the autodiff one by tests.

use crate::expr::Program;
use crate::limits::*;
use crate::symbolic::{Graph, SymbolicError};
use num_dual::DualNum;

/// An axis-aligned box `[lower, upper]` of dimension `dim`.
#[derive(Clone, Debug, PartialEq)]
pub struct BoxSet {
    pub dim: usize,
    pub lower: [f64; MAX_STATES],
    pub upper: [f64; MAX_STATES],
}

impl BoxSet {
    pub fn new(lower: &[f64], upper: &[f64]) -> Self {
        assert_eq!(lower.len(), upper.len());
        assert!(lower.len() <= MAX_STATES);
        let mut b = BoxSet {
            dim: lower.len(),
            lower: [0.0; MAX_STATES],
            upper: [0.0; MAX_STATES],
        };
        b.lower[..b.dim].copy_from_slice(lower);
        b.upper[..b.dim].copy_from_slice(upper);
        b
    }
    pub fn lower(&self) -> &[f64] {
        &self.lower[..self.dim]
    }
    pub fn upper(&self) -> &[f64] {
        &self.upper[..self.dim]
    }
    pub fn contains(&self, v: &[f64]) -> bool {
        v.iter()
            .zip(self.lower().iter().zip(self.upper()))
            .all(|(x, (lo, hi))| *lo <= *x && *x <= *hi)
    }
    pub fn clamp(&self, v: &mut [f64]) {
        for (i, x) in v.iter_mut().enumerate().take(self.dim) {
            *x = x.clamp(self.lower[i], self.upper[i]);
        }
    }
}

/// The drift and input gain: a built-in system (with hand-derived derivatives, the
/// fast path) or one written in the scenario file.
#[derive(Clone, Debug, PartialEq)]
pub enum Dynamics {
    /// The paper's water vehicle (eq. uni-model): state `(x1, x2, theta)`, steering input,
    /// constant forward speed.
    Unicycle { speed: f64 },
    /// The paper's Example: `x1' = x2 (+ w)`, `x2' = u`.
    DoubleIntegrator,
    /// `f` and `g` as expressions of the states ([`crate::expr`]): any `n` and `m`.
    Expr(ExprDynamics),
}

/// A system written in the scenario file: `f_i(x)` and `g_ij(x)` as programs over
/// the states. Its rows are differentiated symbolically at load, with the barriers,
/// into the model's one tape ([`crate::barrier::RowsTape`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ExprDynamics {
    pub states: Vec<String>,
    pub inputs: Vec<String>,
    /// `f[i]`, one per state.
    pub f: Vec<Program>,
    /// `g[i * m + j]`, row-major `n x m`.
    pub g: Vec<Program>,
}

impl ExprDynamics {
    pub fn new(
        states: Vec<String>,
        inputs: Vec<String>,
        f: Vec<Program>,
        g: Vec<Program>,
    ) -> std::result::Result<Self, SymbolicError> {
        // `f` must have a derivative: refused here, naming the system, rather than by
        // the rows' tape.
        let mut graph = Graph::new();
        for p in &f {
            let fi = graph.add_program(p);
            for k in 0..states.len() {
                graph.derivative(fi, k)?;
            }
        }
        Ok(ExprDynamics {
            states,
            inputs,
            f,
            g,
        })
    }
}

impl Dynamics {
    pub fn state_dim(&self) -> usize {
        match self {
            Dynamics::Unicycle { .. } => 3,
            Dynamics::DoubleIntegrator => 2,
            Dynamics::Expr(e) => e.states.len(),
        }
    }

    pub fn input_dim(&self) -> usize {
        match self {
            Dynamics::Expr(e) => e.inputs.len(),
            _ => 1,
        }
    }

    /// `f(x)` for any scalar type (f64 or a dual number).
    pub fn drift<D: DualNum<Primitive = f64>>(&self, x: &[D], f: &mut [D]) {
        match self {
            Dynamics::Unicycle { speed } => {
                let (s, c) = crate::math::sin_cos_d(&x[2]);
                f[0] = c * *speed;
                f[1] = s * *speed;
                f[2] = D::from(0.0);
            }
            Dynamics::DoubleIntegrator => {
                f[0] = x[1].clone();
                f[1] = D::from(0.0);
            }
            Dynamics::Expr(e) => {
                for (fi, p) in f.iter_mut().zip(&e.f) {
                    *fi = p.eval(x);
                }
            }
        }
    }

    /// `g(x)` for any scalar type, row-major `n x m`: `g[i * m + j]`.
    pub fn input_gain<D: DualNum<Primitive = f64>>(&self, _x: &[D], g: &mut [D]) {
        match self {
            Dynamics::Unicycle { .. } => {
                g[0] = D::from(0.0);
                g[1] = D::from(0.0);
                g[2] = D::from(1.0);
            }
            Dynamics::DoubleIntegrator => {
                g[0] = D::from(0.0);
                g[1] = D::from(1.0);
            }
            Dynamics::Expr(e) => {
                for (gij, p) in g.iter_mut().zip(&e.g) {
                    *gij = p.eval(_x);
                }
            }
        }
    }

    /// Puts a state into its canonical chart (the heading into `[-pi, pi)`); the
    /// dynamics are periodic in it, so this changes nothing physical.
    pub fn normalize(&self, x: &mut [f64]) {
        if let Dynamics::Unicycle { .. } = self {
            x[2] = wrap_angle(x[2]);
        }
    }
}

/// Wraps an angle into `[-pi, pi)`.
pub fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    // The common case (within one turn) without a floating-point remainder.
    if (-PI..PI).contains(&a) {
        return a;
    }
    if (-3.0 * PI..-PI).contains(&a) {
        return a + TAU;
    }
    if (PI..3.0 * PI).contains(&a) {
        return a - TAU;
    }
    let r = (a + PI).rem_euclid(TAU) - PI;
    if r.is_finite() {
        r
    } else {
        a
    }
}

/// A complete system: dynamics, disturbance matrix `M` (`n x l`), `W` and optional `U`.
#[derive(Clone, Debug)]
pub struct System {
    pub dynamics: Dynamics,
    /// `M[i][k]`: how disturbance channel `k` enters state `i`.
    pub disturbance_matrix: [[f64; MAX_DISTURBANCES]; MAX_STATES],
    pub w_box: BoxSet,
    pub u_box: Option<BoxSet>,
    /// `L_k` of `|dw_k/dt| <= L_k` (`disturbance.rate_bound`); all zero for the paper's
    /// constant `w`.
    pub rate_bound: [f64; MAX_DISTURBANCES],
}

/// `f`, `df/dx` and `g` at one state, by automatic differentiation: what the reference
/// rows ([`crate::barrier::Barrier::row_autodiff`]) are assembled from.
#[derive(Clone, Debug)]
pub struct SystemAt {
    pub f: [f64; MAX_STATES],
    pub jf: [[f64; MAX_STATES]; MAX_STATES],
    /// `g[i][j]`
    pub g: [[f64; MAX_INPUTS]; MAX_STATES],
}

impl SystemAt {
    fn zero() -> Self {
        SystemAt {
            f: [0.0; MAX_STATES],
            jf: [[0.0; MAX_STATES]; MAX_STATES],
            g: [[0.0; MAX_INPUTS]; MAX_STATES],
        }
    }
}

impl System {
    pub fn n(&self) -> usize {
        self.dynamics.state_dim()
    }
    pub fn m(&self) -> usize {
        self.dynamics.input_dim()
    }
    pub fn l(&self) -> usize {
        self.w_box.dim
    }

    /// `f(x)`, `df/dx(x)` and `g(x)` by automatic differentiation (num-dual).
    pub fn at_autodiff(&self, x: &[f64]) -> SystemAt {
        use nalgebra::DVector;
        use num_dual::{jacobian, DualDVec64};
        let (n, m) = (self.n(), self.m());
        let xv = DVector::from_column_slice(x);
        let (f, jac) = jacobian(
            |v: DVector<DualDVec64>| {
                let mut out = vec![DualDVec64::from(0.0); n];
                self.dynamics.drift(v.as_slice(), &mut out);
                DVector::from_vec(out)
            },
            &xv,
        );
        let mut at = SystemAt::zero();
        for i in 0..n {
            at.f[i] = f[i];
            for k in 0..n {
                at.jf[i][k] = jac[(i, k)];
            }
        }
        let mut g = vec![0.0; n * m];
        self.dynamics.input_gain(x, &mut g);
        for i in 0..n {
            for j in 0..m {
                at.g[i][j] = g[i * m + j];
            }
        }
        at
    }

    /// The disturbed vector field `f(x) + g(x) u + M w`.
    pub fn vector_field(&self, x: &[f64], u: &[f64], w: &[f64], dx: &mut [f64]) {
        let (n, m, l) = (self.n(), self.m(), self.l());
        self.dynamics.drift(x, &mut dx[..n]);
        let mut g = [0.0; MAX_STATES * MAX_INPUTS];
        self.dynamics.input_gain(x, &mut g[..n * m]);
        for i in 0..n {
            for j in 0..m {
                dx[i] += g[i * m + j] * u[j];
            }
            for k in 0..l {
                dx[i] += self.disturbance_matrix[i][k] * w[k];
            }
        }
    }

    /// One RK4 step of length `dt`, with `u` and `w` held over the step (zero-order hold).
    pub fn rk4_step(&self, x: &mut [f64], u: &[f64], w: &[f64], dt: f64) {
        let n = self.n();
        let mut k1 = [0.0; MAX_STATES];
        let mut k2 = [0.0; MAX_STATES];
        let mut k3 = [0.0; MAX_STATES];
        let mut k4 = [0.0; MAX_STATES];
        let mut tmp = [0.0; MAX_STATES];
        self.vector_field(x, u, w, &mut k1);
        for i in 0..n {
            tmp[i] = x[i] + 0.5 * dt * k1[i];
        }
        self.vector_field(&tmp[..n], u, w, &mut k2);
        for i in 0..n {
            tmp[i] = x[i] + 0.5 * dt * k2[i];
        }
        self.vector_field(&tmp[..n], u, w, &mut k3);
        for i in 0..n {
            tmp[i] = x[i] + dt * k3[i];
        }
        self.vector_field(&tmp[..n], u, w, &mut k4);
        for i in 0..n {
            x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        self.dynamics.normalize(&mut x[..n]);
    }
}
