//! Policies map a state to a control. The experts live here; the NN and the DAgger
//! mixture implement the same trait.

use crate::error::{Error, Result};
use crate::qp::{solve_exact, ClarabelQp, QpStatus, RowSet};
use crate::scenario::Scenario;
use std::str::FromStr;
use std::sync::Arc;

/// What happened while computing one control.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Control {
    pub status: QpStatus,
    /// A shield changed the proposed control.
    pub intervened: bool,
}

/// A feedback law `u = pi(x)`.
pub trait Policy: Send {
    /// Writes `pi(x)` into `u` (one entry per input).
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control;

    /// The expert's control at the last state, when this policy computed it (the
    /// DAgger mixture does): the label that comes back with the control.
    fn expert_label(&self) -> Option<[f64; crate::limits::MAX_INPUTS]> {
        None
    }
}

impl<P: Policy + ?Sized> Policy for Box<P> {
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control {
        (**self).control(x, u)
    }
    fn expert_label(&self) -> Option<[f64; crate::limits::MAX_INPUTS]> {
        (**self).expert_label()
    }
}

/// Builds an expert policy by its command-line name.
pub fn expert(name: &str, scenario: Arc<Scenario>) -> Result<ExpertPolicy> {
    ExpertPolicy::new(scenario, name.parse()?)
}

/// Which expert solves the QP.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExpertKind {
    /// Clarabel on the robust QP.
    Qp,
    /// Closed form on the robust QP (single input).
    Exact,
    /// Clarabel on the QP with `w` ignored: the standard HOCBF, for comparison.
    NominalQp,
}

impl FromStr for ExpertKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "qp" => Ok(ExpertKind::Qp),
            "exact" => Ok(ExpertKind::Exact),
            "nominal-qp" => Ok(ExpertKind::NominalQp),
            _ => Err(Error::argument(
                "--policy",
                format!("`{s}` is not an expert (qp, exact, nominal-qp)"),
            )),
        }
    }
}

impl ExpertKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            ExpertKind::Qp => "qp",
            ExpertKind::Exact => "exact",
            ExpertKind::NominalQp => "nominal-qp",
        }
    }
}

/// The CBF-QP expert `pi*` (eq. uni-QP).
pub struct ExpertPolicy {
    scenario: Arc<Scenario>,
    kind: ExpertKind,
    clarabel: ClarabelQp,
}

impl ExpertPolicy {
    pub fn new(scenario: Arc<Scenario>, kind: ExpertKind) -> Result<Self> {
        if kind == ExpertKind::Exact && scenario.system.m() != 1 {
            return Err(Error::argument(
                "--policy",
                format!(
                    "exact solves single-input systems; this one has {} inputs (use qp)",
                    scenario.system.m()
                ),
            ));
        }
        Ok(ExpertPolicy {
            scenario,
            kind,
            clarabel: ClarabelQp::new(),
        })
    }

    pub fn kind(&self) -> ExpertKind {
        self.kind
    }
}

impl Policy for ExpertPolicy {
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control {
        let sc = &*self.scenario;
        let m = sc.system.m();
        let mut u_ref = [0.0; crate::limits::MAX_INPUTS];
        sc.reference.control(x, &mut u_ref);
        let robust = self.kind != ExpertKind::NominalQp;
        let rows = RowSet::build(sc, x, robust);
        let status = match self.kind {
            ExpertKind::Exact => {
                let (v, s) = solve_exact(u_ref[0], &rows, sc.system.u_box.as_ref());
                u[0] = v;
                s
            }
            _ => self
                .clarabel
                .solve(&u_ref[..m], &rows, sc.system.u_box.as_ref(), &mut u[..m]),
        };
        Control {
            status,
            intervened: false,
        }
    }
}
