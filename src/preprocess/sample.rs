//! Seeded random subsampling.

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::cloud::PointCloud;

/// A uniform integer in `0..n` (`n > 0`) by Lemire's multiply-and-reject method. Written out
/// here, not taken from `rand`'s distributions, so that the sequence depends only on ChaCha8's
/// output stream, which is specified and portable, and not on a crate's sampling internals.
fn below(rng: &mut ChaCha8Rng, n: u64) -> u64 {
    let threshold = n.wrapping_neg() % n;
    loop {
        let m = rng.next_u64() as u128 * n as u128;
        if (m as u64) >= threshold {
            return (m >> 64) as u64;
        }
    }
}

/// Keeps `count` points chosen uniformly at random without replacement, in their original
/// order. The choice depends only on `seed`, `count` and the cloud's size (ChaCha8, portable
/// across platforms). If `count >= cloud.len()` the whole cloud is returned.
pub fn random_subsample(cloud: &PointCloud, count: usize, seed: u64) -> PointCloud {
    let n = cloud.len();
    if count >= n {
        return cloud.clone();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Partial Fisher-Yates: the first `count` slots become a uniform random subset.
    let mut idx: Vec<usize> = (0..n).collect();
    for i in 0..count {
        let j = i + below(&mut rng, (n - i) as u64) as usize;
        idx.swap(i, j);
    }
    idx.truncate(count);
    idx.sort_unstable();
    cloud.gather(&idx)
}
