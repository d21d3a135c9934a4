//! Fixed upper bounds on dimensions. They let the hot path (constraint build, exact
//! QP, NN forward pass) and the wire types live on the stack with no allocation.

/// Largest state dimension `n`.
pub const MAX_STATES: usize = 8;
/// Largest input dimension `m`.
pub const MAX_INPUTS: usize = 4;
/// Largest disturbance dimension `l`.
pub const MAX_DISTURBANCES: usize = 4;
/// Largest number of barriers in one scenario.
pub const MAX_BARRIERS: usize = 16;
