//! The nominal (performance) controller `u_ref(x)` that the expert QP tracks.

use crate::expr::Program;
use crate::jit::CompiledTape;
use crate::symbolic::{Graph, SymbolicError};
use crate::system::wrap_angle;

/// How `u_ref` is computed.
#[derive(Clone, Debug, PartialEq)]
pub enum Reference {
    /// The paper's water vehicle: `u_ref = K wrap(theta_ref - theta)`,
    /// `theta_ref = atan2(g2 - x2, g1 - x1)`, with the goal centre `g`.
    Heading {
        gain: f64,
        position: [usize; 2],
        heading: usize,
        target: [f64; 2],
    },
    /// A PD law for a double integrator: `u = -kp (x[pos] - target) - kd x[vel]`.
    Pd {
        kp: f64,
        kd: f64,
        position: usize,
        velocity: usize,
        target: f64,
    },
    /// Written in the scenario file: one expression of the states per input, and
    /// all of them compiled into one tape ([`Reference::expr`]).
    Expr {
        u: Vec<Program>,
        compiled: CompiledTape,
    },
}

impl Reference {
    /// The reference written as expressions, compiled like the rows.
    pub fn expr(u: Vec<Program>) -> Result<Reference, SymbolicError> {
        let mut graph = Graph::new();
        let outputs: Vec<_> = u.iter().map(|p| graph.add_program(p)).collect();
        let compiled = CompiledTape::new(graph.tape(&outputs)?);
        Ok(Reference::Expr { u, compiled })
    }

    /// `u_ref(x)` into `u` (one entry per input).
    pub fn control(&self, x: &[f64], u: &mut [f64]) {
        match self {
            Reference::Heading {
                gain,
                position,
                heading,
                target,
            } => {
                let theta_ref =
                    crate::math::atan2(target[1] - x[position[1]], target[0] - x[position[0]]);
                u[0] = gain * wrap_angle(theta_ref - x[*heading]);
            }
            Reference::Pd {
                kp,
                kd,
                position,
                velocity,
                target,
            } => {
                u[0] = -kp * (x[*position] - target) - kd * x[*velocity];
            }
            Reference::Expr { compiled, .. } => {
                compiled.with_outputs(x, |values| u[..values.len()].copy_from_slice(values))
            }
        }
    }
}
