//! The math of cbfd, with no I/O: control-affine systems under bounded additive
//! disturbance, robust high-order control barrier functions (the paper's HOCBFD),
//! the expert QP, and the simulator that steps them.
//!
//! Each idea of the paper lives in one module:
//! - [`system`]: `x' = f(x) + g(x)u + M w` (eq. dist), written once over any scalar;
//! - [`barrier`]: the psi series (eq. series), the robust row (eq. HOCBD2) and the
//!   worst-case disturbance `w_opt`;
//! - [`qp`]: the expert (eq. uni-QP), exact for one input and with Clarabel;
//! - [`model`]: the model (system, barriers, reference, goal, `X0`, `dt`);
//!   [`scenario`] reads it and the run settings from a file;
//! - [`simulate`]: the one stepper used by `cbfd simulate` and the plant; [`shard`]
//!   splits a run into pieces that merge into the whole run's result;
//! - [`nn`]: the imitating network's f32 forward pass and the policies on it;
//! - [`falsify`]: the search for counterexamples that the paper's conclusion
//!   proposes to feed back into Algorithm 1 (which lives in `cbfd-learn`);
//! - [`certify`]: a proof, box by box, that the network meets its robust rows (the
//!   paper leaves verification to future work), over [`interval`]s, with the
//!   sampled-data margin of the held control from [`held_step`]; [`certificate`]
//!   is its verified boxes as a lookup for the shield;
//! - [`expr`] and [`symbolic`]: the expressions of a scenario file and their
//!   derivatives, taken symbolically at load into one tape per model, which [`jit`]
//!   compiles to machine code: the one path of every robust row.

pub mod barrier;
pub mod certificate;
pub mod certify;
pub mod disturbance;
pub mod error;
pub mod expr;
pub mod falsify;
pub mod held_step;
pub mod interval;
pub mod jit;
pub mod leaves;
pub mod limits;
pub mod math;
pub mod matrix;
pub mod model;
pub mod nn;
pub mod policy;
pub mod qp;
pub mod reference;
pub mod row_gradients;
pub mod scenario;
pub mod shard;
pub mod simulate;
pub mod symbolic;
pub mod system;
pub mod torch;

pub use error::{Error, Result};
pub use model::Model;
pub use scenario::Scenario;

/// The commonly used types, for `use cbfd_core::prelude::*`.
pub mod prelude {
    pub use crate::barrier::{Barrier, Constraint, RobustRow, RowSet, Shape};
    pub use crate::disturbance::{Disturbance, DisturbanceSpec};
    pub use crate::error::{Error, Result};
    pub use crate::falsify::{falsify, FalsifyReport, FalsifySettings};
    pub use crate::limits::*;
    pub use crate::model::{Goal, Model};
    pub use crate::policy::{Control, ExpertPolicy, Policy, PolicyKind};
    pub use crate::qp::QpStatus;
    pub use crate::scenario::{RunSettings, Scenario};
    pub use crate::simulate::{EpisodeEnd, EpisodeSummary, Stepper, Summary};
    pub use crate::system::{BoxSet, Dynamics, System};
}
