//! cbfd's processes over iceoryx2 shared memory: the wire types ([`wire`]), the
//! services of an instance ([`services`]), the plant, the controller and the
//! supervisor (`cbfd up`).

pub mod children;
pub mod controller;
pub mod echo;
pub mod pacing;
pub mod plant;
pub mod policies;
pub mod rt;
pub mod services;
pub mod signals;
pub mod supervisor;
pub mod waiting;
pub mod wire;
