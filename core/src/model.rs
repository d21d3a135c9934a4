//! The model: everything the math and the control loop need, and nothing about how
//! a run is carried out. `x' = f(x) + g(x) u + M w` with `W` and `U` ([`System`]),
//! the barriers, the reference controller, the goal, `X0` and the step `dt`.
//! Run settings (horizons, DAgger, the network) live in
//! [`crate::scenario::RunSettings`].
//!
//! [`Model::hash`] fingerprints what changes what a policy should do here (see
//! [`Model::canonical_bytes`] for exactly which numbers, in which order); a weights
//! file carries it, so that a network is never run on a model it was not trained for.

use crate::barrier::{Barrier, Constraint, RobustRow, RowSet, RowsTape, Shape};
use crate::error::{Error, Result};
use crate::limits::*;
use crate::reference::Reference;
use crate::symbolic::SymbolicError;
use crate::system::{BoxSet, Dynamics, System};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};

/// The goal region `sum_j (x[states[j]] - center[j])^2 < radius_sq`.
#[derive(Clone, Debug, PartialEq)]
pub struct Goal {
    pub states: Vec<usize>,
    pub center: Vec<f64>,
    pub radius_sq: f64,
}

impl Goal {
    pub fn contains(&self, x: &[f64]) -> bool {
        let d2: f64 = self
            .states
            .iter()
            .zip(&self.center)
            .map(|(s, c)| (x[*s] - c).powi(2))
            .sum();
        d2 < self.radius_sq
    }
}

/// A validated model (built by [`crate::scenario::Scenario`] from a scenario file).
#[derive(Clone, Debug)]
pub struct Model {
    pub name: String,
    pub system: System,
    pub barriers: Vec<Barrier>,
    pub reference: Reference,
    pub goal: Option<Goal>,
    /// `X0`, the initial states.
    pub initial: BoxSet,
    /// The integration step (s).
    pub dt: f64,
    /// FNV-1a of [`Model::canonical_bytes`].
    pub hash: u64,
    /// Every row in one compiled tape (see [`Model::compile_rows`]): the one path of
    /// the rows, for every system.
    pub(crate) rows_tape: RowsTape,
    /// Pairs of states drawn as positions on the map (`[map] positions`; default the
    /// first two states). For pictures only: not in the hash.
    pub map_positions: Vec<[usize; 2]>,
}

impl Model {
    /// The numbers that decide what a policy should do, in a fixed order, each `f64`
    /// as its 8 little-endian bytes and each count or index as a `u64`: a version
    /// tag; the dynamics (a kind code and its parameters); `n`, `m`, `l`; `M` row by
    /// row; `W`; the rate bound of `w` when one is set (a tag, then its bounds); `U` (a presence
    /// flag, then its bounds); each barrier (kind code,
    /// its states and numbers, relative degree, gains); the reference (kind code,
    /// indices, gains, target); the goal (presence, states, centre, radius); `X0`;
    /// `dt`. Names and the map are left out: they change no control.
    pub fn canonical_bytes(&self) -> Vec<u8> {
        let mut words: Vec<u64> = Vec::new();
        let num = |w: &mut Vec<u64>, v: f64| w.push(v.to_bits());
        let int = |w: &mut Vec<u64>, v: usize| w.push(v as u64);
        words.push(0x6362_6664_6d31); // "cbfdm1"
        let sys = &self.system;
        match &sys.dynamics {
            Dynamics::Unicycle { speed } => {
                int(&mut words, 1);
                num(&mut words, *speed);
            }
            Dynamics::DoubleIntegrator => int(&mut words, 2),
            Dynamics::Expr(e) => {
                int(&mut words, 3);
                for p in e.f.iter().chain(&e.g) {
                    p.canonical_words(&mut words);
                }
            }
        }
        let (n, m, l) = (sys.n(), sys.m(), sys.l());
        for d in [n, m, l] {
            int(&mut words, d);
        }
        for row in &sys.disturbance_matrix[..n] {
            for v in &row[..l] {
                num(&mut words, *v);
            }
        }
        for v in sys.w_box.lower().iter().chain(sys.w_box.upper()) {
            num(&mut words, *v);
        }
        // The rate bound only when set, so that the paper's models keep their hashes.
        if sys.rate_bound[..l].iter().any(|r| *r != 0.0) {
            int(&mut words, 0x7261_7465); // "rate"
            for r in &sys.rate_bound[..l] {
                num(&mut words, *r);
            }
        }
        match &sys.u_box {
            Some(b) => {
                int(&mut words, 1);
                for v in b.lower().iter().chain(b.upper()) {
                    num(&mut words, *v);
                }
            }
            None => int(&mut words, 0),
        }
        int(&mut words, self.barriers.len());
        for b in &self.barriers {
            match &b.shape {
                Shape::Circle {
                    states,
                    center,
                    radius_sq,
                } => {
                    int(&mut words, 1);
                    int(&mut words, states.len());
                    for (s, c) in states.iter().zip(center) {
                        int(&mut words, *s);
                        num(&mut words, *c);
                    }
                    num(&mut words, *radius_sq);
                }
                Shape::HalfSpace { normal, offset } => {
                    int(&mut words, 2);
                    int(&mut words, normal.len());
                    for a in normal {
                        num(&mut words, *a);
                    }
                    num(&mut words, *offset);
                }
                Shape::Expr {
                    program, margin, ..
                } => {
                    int(&mut words, 3);
                    program.canonical_words(&mut words);
                    num(&mut words, *margin);
                }
            }
            int(&mut words, b.relative_degree);
            for k in &b.gains[..b.relative_degree] {
                num(&mut words, *k);
            }
        }
        match &self.reference {
            Reference::Heading {
                gain,
                position,
                heading,
                target,
            } => {
                int(&mut words, 1);
                num(&mut words, *gain);
                int(&mut words, position[0]);
                int(&mut words, position[1]);
                int(&mut words, *heading);
                num(&mut words, target[0]);
                num(&mut words, target[1]);
            }
            Reference::Pd {
                kp,
                kd,
                position,
                velocity,
                target,
            } => {
                int(&mut words, 2);
                num(&mut words, *kp);
                num(&mut words, *kd);
                int(&mut words, *position);
                int(&mut words, *velocity);
                num(&mut words, *target);
            }
            Reference::Expr { u, .. } => {
                int(&mut words, 3);
                for p in u {
                    p.canonical_words(&mut words);
                }
            }
        }
        match &self.goal {
            Some(g) => {
                int(&mut words, 1);
                int(&mut words, g.states.len());
                for (s, c) in g.states.iter().zip(&g.center) {
                    int(&mut words, *s);
                    num(&mut words, *c);
                }
                num(&mut words, g.radius_sq);
            }
            None => int(&mut words, 0),
        }
        for v in self.initial.lower().iter().chain(self.initial.upper()) {
            num(&mut words, *v);
        }
        num(&mut words, self.dt);
        words.iter().flat_map(|w| w.to_le_bytes()).collect()
    }

    /// The names of the states in expressions: the file's for a system written as
    /// expressions, `x1`..`xn` for a built-in one.
    pub fn state_names(&self) -> Vec<String> {
        match &self.system.dynamics {
            Dynamics::Expr(e) => e.states.clone(),
            _ => (1..=self.system.n()).map(|i| format!("x{i}")).collect(),
        }
    }

    /// The inputs' names (`u` for a built-in system).
    pub fn input_names(&self) -> Vec<String> {
        match &self.system.dynamics {
            Dynamics::Expr(e) => e.inputs.clone(),
            _ => vec!["u".to_string()],
        }
    }

    /// FNV-1a of [`Model::canonical_bytes`].
    pub fn compute_hash(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in self.canonical_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        h
    }

    /// Every barrier's row at `x` as a constraint on `u`: robust (eq. HOCBD2, the
    /// worst `w`) or nominal (`w = 0`, the standard HOCBF).
    pub fn rows(&self, x: &[f64], robust: bool) -> RowSet {
        let mut set = RowSet {
            len: self.barriers.len(),
            rows: [Constraint::default(); MAX_BARRIERS],
        };
        self.rows_tape
            .constraints(&self.barriers, x, &self.system.w_box, robust, &mut set);
        set
    }

    /// `min_i h_i(x)` and the index of that barrier.
    pub fn min_h(&self, x: &[f64]) -> (f64, usize) {
        let mut best = (f64::INFINITY, 0);
        for (i, b) in self.barriers.iter().enumerate() {
            let h = b.h(x);
            if h < best.0 {
                best = (h, i);
            }
        }
        best
    }

    /// The `w` in `W` that minimizes `min_i psi_{m_i}(x, u, w)` over every barrier at
    /// the applied `u`: a per-step adversary. Exact, because the minimum over `w` of
    /// the minimum over `i` is the minimum over `i` of each barrier's own
    /// `Lg Lf^{m-1} h_i . u + Psi_i + min_W P_i`, attained at that barrier's `w_opt`.
    /// It does not plan: it pushes whichever row is lowest now, not the trajectory
    /// towards the barrier that is easiest to reach later.
    pub fn worst_disturbance(&self, x: &[f64], u: &[f64]) -> [f64; MAX_DISTURBANCES] {
        let mut best = (f64::INFINITY, [0.0; MAX_DISTURBANCES]);
        self.for_each_row(x, |_, row| {
            let (w, p) = row.worst_case(&self.system.w_box);
            let psi = row.psi_m(u, &[0.0; MAX_DISTURBANCES]) + p;
            if psi < best.0 {
                best = (psi, w);
            }
        });
        best.1
    }

    /// Hands `visit` each barrier's robust row at `x`, in order.
    pub fn for_each_row(&self, x: &[f64], visit: impl FnMut(usize, &RobustRow)) {
        self.rows_tape.rows(&self.barriers, x, visit)
    }

    /// Barrier `i`'s robust row at `x` (every row is computed: for a single look).
    pub fn row(&self, i: usize, x: &[f64]) -> RobustRow {
        let mut found = None;
        self.for_each_row(x, |k, row| {
            if k == i {
                found = Some(row.clone());
            }
        });
        found.expect("a barrier of this model")
    }

    /// The rows' tape, compiled.
    pub fn rows_tape(&self) -> &RowsTape {
        &self.rows_tape
    }

    /// Compiles every barrier's rows into one tape (after any change to the barriers);
    /// refuses derivatives that do not fit a tape.
    pub fn compile_rows(&mut self) -> std::result::Result<(), SymbolicError> {
        self.rows_tape = RowsTape::new(&self.system, &self.barriers)?;
        Ok(())
    }

    /// The smallest [`crate::barrier::RobustRow::safe_set_margin`] over the barriers:
    /// `>= 0` iff the robust HOCBF guarantees safety from `x` (the paper asks `X0` to
    /// lie in this set).
    pub fn safe_set_margin(&self, x: &[f64]) -> f64 {
        let mut margin = f64::INFINITY;
        self.for_each_row(x, |_, row| {
            margin = margin.min(row.safe_set_margin(&self.system.w_box));
        });
        margin
    }

    /// The smallest [`crate::barrier::RobustRow::union_set_margin`] over the
    /// barriers: `>= 0` on `C_1 n C_2(w_j)` for some `w_j` per barrier, a superset of
    /// the union over `w` of `C_1 n C_2(w)` for all barriers at once. The certificate
    /// proves the rows there.
    pub fn union_set_margin(&self, x: &[f64]) -> f64 {
        let mut margin = f64::INFINITY;
        self.for_each_row(x, |_, row| {
            margin = margin.min(row.union_set_margin(&self.system.w_box));
        });
        margin
    }

    /// `count` initial states drawn uniformly from `X0` with `seed`.
    pub fn sample_initial_states(&self, count: usize, seed: u64) -> Vec<Vec<f64>> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..count)
            .map(|_| self.sample_initial_state(&mut rng))
            .collect()
    }

    /// One state drawn uniformly from `X0` (a pinned coordinate keeps its value).
    pub fn sample_initial_state(&self, rng: &mut Xoshiro256PlusPlus) -> Vec<f64> {
        (0..self.system.n())
            .map(|i| {
                let (lo, hi) = (self.initial.lower[i], self.initial.upper[i]);
                if lo < hi {
                    rng.random_range(lo..hi)
                } else {
                    lo
                }
            })
            .collect()
    }

    /// The teacher's model for DAgger: every circle grown by `margin` in `h`, every
    /// expression barrier's `h` lowered by it.
    pub fn with_label_margin(&self, margin: f64) -> Model {
        let mut model = self.clone();
        if margin > 0.0 {
            for b in &mut model.barriers {
                match &mut b.shape {
                    Shape::Circle { radius_sq, .. } => *radius_sq += margin,
                    Shape::Expr { margin: m, .. } => *m += margin,
                    Shape::HalfSpace { .. } => {}
                }
            }
            model
                .compile_rows()
                .expect("the margin adds a constant to h: the tape has the same size");
        }
        model
    }

    /// This model with `X0` pinned to one state (to replay a case). The hash is
    /// kept: a policy trained for the model applies unchanged.
    pub fn with_initial_state(&self, x0: &[f64]) -> Result<Model> {
        self.check_state("x0", x0)?;
        let mut model = self.clone();
        model.initial.lower[..x0.len()].copy_from_slice(x0);
        model.initial.upper[..x0.len()].copy_from_slice(x0);
        Ok(model)
    }

    /// Checks a state given by a user or a peer (`what` names it): length and
    /// finiteness.
    pub fn check_state(&self, what: &str, x: &[f64]) -> Result<()> {
        let n = self.system.n();
        if x.len() != n {
            return Err(Error::argument(
                what,
                format!("expected {n} values (the state dimension), got {}", x.len()),
            ));
        }
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            return Err(Error::argument(
                what,
                format!("entry {i} is not finite ({})", x[i]),
            ));
        }
        Ok(())
    }
}
