//! The clients of cbfd: in-process tools over the math library (`eval`,
//! `simulate`) and the clients of the running daemon.

pub mod demo;
pub mod eval;
pub mod files;
pub mod simulate;
pub mod table;
