//! Policies map a state to a control. [`PolicyKind`] names every policy cbfd has,
//! once, for the CLI, the wire, the controller, the bench, evaluate and falsify. The
//! experts and the policies on the network ([`crate::nn`]'s forward pass) live here,
//! and [`build_policy`] builds any of them.

use crate::barrier::RowSet;
use crate::certificate::Certificate;
use crate::error::{Error, Result};
use crate::held_step::HeldStep;
use crate::interval::Interval;
use crate::limits::MAX_INPUTS;
use crate::model::Model;
use crate::nn::Mlp;
use crate::qp::{solve_exact, solve_exact_inputs, ClarabelQp, QpStatus};
use crate::symbolic::Scalar;
use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

/// Every policy cbfd can run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PolicyKind {
    /// The robust expert QP (eq. uni-QP) by Clarabel.
    Qp,
    /// The robust expert QP in closed form (single input).
    Exact,
    /// The QP with `w` ignored: the standard HOCBF, for comparison.
    NominalQp,
    /// The trained network alone.
    Nn,
    /// The network, projected onto the robust rows when it violates one.
    Shielded,
    /// The shield that trusts the network where its certificate proves it (no rows
    /// built there), and checks it everywhere else.
    Certified,
    /// DAgger's mixture `beta pi* + (1 - beta) pi^`, labelled by the teacher.
    Mix,
}

impl PolicyKind {
    pub const ALL: [PolicyKind; 7] = [
        PolicyKind::Qp,
        PolicyKind::Exact,
        PolicyKind::NominalQp,
        PolicyKind::Nn,
        PolicyKind::Shielded,
        PolicyKind::Certified,
        PolicyKind::Mix,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            PolicyKind::Qp => "qp",
            PolicyKind::Exact => "exact",
            PolicyKind::NominalQp => "nominal-qp",
            PolicyKind::Nn => "nn",
            PolicyKind::Shielded => "shielded",
            PolicyKind::Certified => "certified",
            PolicyKind::Mix => "mix",
        }
    }

    /// Whether the policy runs a trained network (and so needs weights).
    pub fn needs_weights(&self) -> bool {
        matches!(
            self,
            PolicyKind::Nn | PolicyKind::Shielded | PolicyKind::Certified
        )
    }
}

impl FromStr for PolicyKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        PolicyKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| {
                Error::argument(
                    "policy",
                    format!("unknown policy `{s}` (qp, exact, nominal-qp, nn, shielded, certified, mix)"),
                )
            })
    }
}

impl fmt::Display for PolicyKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What happened while computing one control.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Control {
    pub status: QpStatus,
    /// A shield changed the network's control.
    pub intervened: bool,
    /// The safety filter (the QP of an expert, the shield of `shielded`) changed the
    /// nominal control: `u_ref` for an expert, the network's output for `shielded`.
    pub filtered: bool,
}

/// A feedback law `u = pi(x)`.
pub trait Policy {
    /// Writes `pi(x)` into `u` (one entry per input).
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control;

    /// The expert's control at the last state, when this policy computed it (the
    /// DAgger mixture does): the label that comes back with the control.
    fn expert_label(&self) -> Option<[f64; MAX_INPUTS]> {
        None
    }
}

impl<P: Policy + ?Sized> Policy for Box<P> {
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control {
        (**self).control(x, u)
    }
    fn expert_label(&self) -> Option<[f64; MAX_INPUTS]> {
        (**self).expert_label()
    }
}

/// The CBF-QP expert `pi*` (eq. uni-QP): `qp`, `exact` or `nominal-qp`.
pub struct ExpertPolicy {
    model: Arc<Model>,
    kind: PolicyKind,
    clarabel: ClarabelQp,
}

/// A filtered control differs from the nominal one by more than this (relative).
const FILTER_TOL: f64 = 1e-12;

impl ExpertPolicy {
    pub fn new(model: Arc<Model>, kind: PolicyKind) -> Result<Self> {
        match kind {
            PolicyKind::Qp | PolicyKind::NominalQp | PolicyKind::Exact => {}
            k => {
                return Err(Error::argument(
                    "policy",
                    format!("`{k}` is not an expert (qp, exact, nominal-qp)"),
                ))
            }
        }
        Ok(ExpertPolicy {
            model,
            kind,
            clarabel: ClarabelQp::new(),
        })
    }
}

impl ExpertPolicy {
    /// The expert's QP at `x` with the nominal control `u_ref` (the scenario's
    /// reference in [`Policy::control`]; an agent's action in a safety filter): `u`, and
    /// the rows it was solved against.
    pub fn solve(&self, x: &[f64], u_ref: &[f64], u: &mut [f64]) -> (QpStatus, RowSet) {
        let rows = self.model.rows(x, self.kind != PolicyKind::NominalQp);
        (self.solve_rows(&rows, u_ref, u), rows)
    }

    /// The QP over given rows: exact for `exact`, Clarabel otherwise.
    pub fn solve_rows(&self, rows: &RowSet, u_ref: &[f64], u: &mut [f64]) -> QpStatus {
        let model = &*self.model;
        let m = model.system.m();
        let u_box = model.system.u_box.as_ref();
        match self.kind {
            PolicyKind::Exact if m == 1 => {
                let (v, s) = solve_exact(u_ref[0], rows, u_box);
                u[0] = v;
                s
            }
            // Several inputs: exact where the rows admit a `u`; the relaxed problem
            // (rare: the first steps from outside the safe set) is Clarabel's.
            PolicyKind::Exact => match solve_exact_inputs(&u_ref[..m], rows, u_box, &mut u[..m]) {
                Some(s) => s,
                None => self.clarabel.solve(&u_ref[..m], rows, u_box, &mut u[..m]),
            },
            _ => self.clarabel.solve(&u_ref[..m], rows, u_box, &mut u[..m]),
        }
    }
}

impl Policy for ExpertPolicy {
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control {
        let m = self.model.system.m();
        let mut u_ref = [0.0; MAX_INPUTS];
        self.model.reference.control(x, &mut u_ref);
        // The rows stay on this frame (no copy out on the controller's path).
        let rows = self.model.rows(x, self.kind != PolicyKind::NominalQp);
        let status = self.solve_rows(&rows, &u_ref[..m], u);
        Control {
            status,
            intervened: false,
            filtered: changed(&u_ref[..m], &u[..m]),
        }
    }
}

/// Whether `u` differs from `nominal` beyond rounding.
pub fn changed(nominal: &[f64], u: &[f64]) -> bool {
    nominal
        .iter()
        .zip(u)
        .any(|(a, b)| (a - b).abs() > FILTER_TOL * (1.0 + a.abs()))
}

/// `u = pi_hat(x)`.
pub struct NnPolicy {
    pub mlp: Arc<Mlp>,
}

impl Policy for NnPolicy {
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control {
        self.mlp.forward(x, u);
        Control::default()
    }
}

/// The NN checked against the robust rows and `U`, and projected onto them when it
/// violates: `min |u - u_nn|^2` s.t. the rows and `U` (the expert QP with
/// `u_ref = u_nn`), solved exactly for any `m`.
pub struct ShieldedPolicy {
    pub mlp: Arc<Mlp>,
    /// The exact expert, asked with `u_ref = u_nn` where the network violates.
    expert: ExpertPolicy,
    certificate: Option<Arc<Certificate>>,
    /// With a certificate: the held step of its hold, whose margin the rows get
    /// outside the proven cells (the sampled-data rows), and `U` as intervals
    /// (`None`: unbounded).
    held: Option<(HeldStep, Option<Vec<Interval>>)>,
}

impl ShieldedPolicy {
    pub fn new(mlp: Arc<Mlp>, model: Arc<Model>) -> Self {
        ShieldedPolicy {
            mlp,
            expert: ExpertPolicy {
                model,
                kind: PolicyKind::Exact,
                clarabel: ClarabelQp::new(),
            },
            certificate: None,
            held: None,
        }
    }

    /// The shield that trusts the network where `certificate` proves it (verified or
    /// cleared cells: no rows are built there), and elsewhere checks it against the
    /// *sampled-data* rows, each grown by the held-step margin of the certificate's
    /// hold at the state, over every control the answer can take, and solves its
    /// expert over them (docs/math.md, the certified shield). That is `U`; without a
    /// bounded `U`, a box around the network's control and the continuous-time
    /// expert's, and an answer outside that box is `Relaxed` (the margin does not
    /// cover it).
    pub fn with_certificate(mut self, certificate: Arc<Certificate>) -> Result<Self> {
        let model = &self.expert.model;
        if certificate.hold() > 0.0 {
            let step = HeldStep::new(&model.system, &model.barriers, certificate.hold())
                .map_err(|e| Error::argument("certificate", format!("the held step: {e}")))?;
            let m = model.system.m();
            let u = model.system.u_box.as_ref().map(|b| {
                (0..m)
                    .map(|j| Interval::new(b.lower[j], b.upper[j]))
                    .collect()
            });
            self.held = Some((step, u));
        }
        self.certificate = Some(certificate);
        Ok(self)
    }

    /// Grows each of `rows` by the held-step margin at `x` over the controls `cover`.
    fn add_margins(step: &HeldStep, x: &[f64], cover: &[Interval], rows: &mut RowSet) {
        let b: Vec<Interval> = x.iter().map(|v| Interval::point(*v)).collect();
        let mut margins = [0.0; crate::limits::MAX_BARRIERS];
        step.margins(&b, cover, &mut margins[..rows.len]);
        for (row, g) in rows.rows[..rows.len].iter_mut().zip(margins) {
            row.b = Interval::point(row.b).add(Interval::point(g)).hi;
        }
    }
}

/// Tolerance of the shield's check (a row violated by less is left alone).
pub const SHIELD_TOL: f64 = 1e-9;

impl Policy for ShieldedPolicy {
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control {
        let sc = &*self.expert.model;
        let m = sc.system.m();
        let mut proposed = [0.0; MAX_INPUTS];
        self.mlp.forward(x, &mut proposed[..m]);
        if self.certificate.as_ref().is_some_and(|c| c.verified(x)) {
            u[..m].copy_from_slice(&proposed[..m]);
            return Control::default();
        }
        let mut rows = sc.rows(x, true);
        // Without a bounded `U`: the controls the margin covers.
        let mut cover: Option<Vec<Interval>> = None;
        if let Some((step, u_box)) = &self.held {
            let around = match u_box {
                Some(b) => b.clone(),
                None => {
                    let mut expert = [0.0; MAX_INPUTS];
                    self.expert
                        .solve_rows(&rows, &proposed[..m], &mut expert[..m]);
                    let c: Vec<Interval> = (0..m)
                        .map(|j| {
                            let hull =
                                Interval::point(proposed[j]).hull(&Interval::point(expert[j]));
                            hull.widen(1.0 + 0.5 * hull.width() + 0.1 * hull.mag())
                        })
                        .collect();
                    cover = Some(c.clone());
                    c
                }
            };
            ShieldedPolicy::add_margins(step, x, &around, &mut rows);
        }
        let covered = |u: &[f64]| {
            cover
                .as_ref()
                .is_none_or(|c| c.iter().zip(u).all(|(c, v)| c.contains(*v)))
        };
        let in_box = sc
            .system
            .u_box
            .as_ref()
            .is_none_or(|b| b.contains(&proposed[..m]));
        if rows.violation(&proposed[..m]) <= SHIELD_TOL && in_box && covered(&proposed[..m]) {
            u[..m].copy_from_slice(&proposed[..m]);
            return Control::default();
        }
        let mut status = self.expert.solve_rows(&rows, &proposed[..m], u);
        if status == QpStatus::Solved && !covered(&u[..m]) {
            status = QpStatus::Relaxed;
        }
        Control {
            status,
            intervened: true,
            filtered: true,
        }
    }
}

/// DAgger's mixture `pi_i = beta pi* + (1 - beta) pi_hat_i`; the expert's control at
/// every state is kept as the label.
pub struct MixPolicy {
    expert: ExpertPolicy,
    mlp: Option<Arc<Mlp>>,
    beta: f64,
    label: [f64; MAX_INPUTS],
}

impl MixPolicy {
    /// The mixture with `teacher` as `pi*` (the model, or a more cautious copy of it:
    /// `dagger.label_margin`). Without a network it is the expert (`beta` is then 1).
    pub fn new(teacher: Arc<Model>, mlp: Option<Arc<Mlp>>, beta: f64) -> Result<Self> {
        if !(0.0..=1.0).contains(&beta) {
            return Err(Error::argument(
                "beta",
                format!("must lie in [0, 1], got {beta}"),
            ));
        }
        let kind = PolicyKind::Exact;
        Ok(MixPolicy {
            expert: ExpertPolicy::new(teacher, kind)?,
            beta: if mlp.is_some() { beta } else { 1.0 },
            mlp,
            label: [0.0; MAX_INPUTS],
        })
    }
}

impl Policy for MixPolicy {
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control {
        let m = u.len();
        let c = self.expert.control(x, &mut self.label[..m]);
        match &self.mlp {
            Some(mlp) if self.beta < 1.0 => {
                let mut nn = [0.0; MAX_INPUTS];
                mlp.forward(x, &mut nn[..m]);
                for j in 0..m {
                    u[j] = self.beta * self.label[j] + (1.0 - self.beta) * nn[j];
                }
            }
            _ => u.copy_from_slice(&self.label[..m]),
        }
        c
    }
    fn expert_label(&self) -> Option<[f64; MAX_INPUTS]> {
        Some(self.label)
    }
}

/// Builds any policy: the experts, or the NN policies from parsed weights. `mix`
/// labels with the model grown by `label_margin` (see [`Model::with_label_margin`]).
pub fn build_policy(
    kind: PolicyKind,
    model: Arc<Model>,
    mlp: Option<Arc<Mlp>>,
    certificate: Option<Arc<Certificate>>,
    beta: f64,
    label_margin: f64,
) -> Result<Box<dyn Policy>> {
    if let Some(m) = &mlp {
        m.check_against(&model)?;
    }
    let need = |mlp: Option<Arc<Mlp>>| {
        mlp.ok_or_else(|| {
            Error::argument(
                "weights",
                format!("policy `{kind}` needs trained weights: no weights given"),
            )
        })
    };
    Ok(match kind {
        PolicyKind::Nn => Box::new(NnPolicy { mlp: need(mlp)? }),
        PolicyKind::Shielded => Box::new(ShieldedPolicy::new(need(mlp)?, model)),
        PolicyKind::Certified => {
            let mlp = need(mlp)?;
            let certificate = certificate.ok_or_else(|| {
                Error::argument(
                    "certificate",
                    "policy `certified` needs the network's certificate: none given \
                     (`--certificate`, which `controller`, `up` and `bench` take)",
                )
            })?;
            certificate.check_against(&model, &mlp)?;
            // The plant samples every `dt`.
            certificate.check_period(model.dt)?;
            Box::new(ShieldedPolicy::new(mlp, model).with_certificate(certificate)?)
        }
        PolicyKind::Mix => Box::new(MixPolicy::new(
            Arc::new(model.with_label_margin(label_margin)),
            mlp,
            beta,
        )?),
        PolicyKind::Qp | PolicyKind::Exact | PolicyKind::NominalQp => {
            Box::new(ExpertPolicy::new(model, kind)?)
        }
    })
}

/// Whether the shield's answer satisfies every robust row (for tests and audits).
pub fn satisfies_rows(model: &Model, x: &[f64], u: &[f64]) -> bool {
    model.rows(x, true).violation(u) <= 1e-7
}
