//! cbfd on ROS 2: the controller and the plant as ROS 2 nodes, over the pure-Rust
//! `ros2-client` (RustDDS), in a crate of its own so the iceoryx2 daemon links no
//! DDS. The policies, the stepper and the state checks are the daemon's and core's;
//! this crate adds only the messages ([`msgs`]), the node ([`dds`]) and the loops.

pub mod args;
pub mod bench;
pub mod controller;
pub mod dds;
pub mod filter;
pub mod health;
pub mod msgs;
pub mod plant;
pub mod settings;
