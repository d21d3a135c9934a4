//! How a run is split into pieces that give the whole run's result when merged: the
//! shards of a Monte-Carlo, the pieces of a search, and the seed of each episode.

use serde::{Deserialize, Serialize};

/// A share of a Monte-Carlo: the episodes whose global index `i` has
/// `i mod count == index`, each seeded from `i` as in the whole run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The whole run.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    pub fn holds(&self, i: usize) -> bool {
        i % self.count == self.index
    }
}

/// Piece `p` of a search split into `pieces` independent ones (the falsifier's
/// islands, the certificate's parts): its share of `budget` (the remainder to the
/// first pieces) and its seed (`seed` itself when there is one piece, so that one
/// piece is the unsplit search).
pub fn piece(budget: usize, seed: u64, pieces: usize, p: usize) -> (usize, u64) {
    let share = budget / pieces + usize::from(p < budget % pieces);
    let seed = if pieces == 1 {
        seed
    } else {
        episode_seed(seed, p)
    };
    (share, seed)
}

/// The disturbance seed of episode `i` of a run seeded with `seed`.
pub fn episode_seed(seed: u64, i: usize) -> u64 {
    seed.wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(i as u64)
        .rotate_left(17)
}
