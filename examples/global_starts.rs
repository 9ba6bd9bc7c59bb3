//! Prints, as JSON, the random starts of `tests/global_bunny.rs` (seeds 45 and 315, the same
//! draws), so that another tool can run from exactly the same poses:
//! `[{pair, k, motion, truth}]` with `motion` applied to the source cloud and
//! `truth` = T_target_(moved source) (row-major 4x4).
//!
//!     cargo run --release --example global_starts -- 50 > /tmp/global_starts.json

use std::path::PathBuf;

use d2reg::funnel::{bunny_conf_truth, random_motion};
use d2reg::se3::to_matrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn main() -> Result<(), d2reg::Error> {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(50);
    let conf = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/stanford_bunny/bun.conf"
    ));
    let mut out = Vec::new();
    for (source, seed) in [("bun045.ply", 45u64), ("bun315.ply", 315)] {
        let truth = bunny_conf_truth(&conf, source, "bun000.ply")?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for k in 0..n {
            let m = random_motion(&mut rng, 0.05);
            out.push(serde_json::json!({
                "pair": source, "k": k, "motion": to_matrix(&m), "truth": to_matrix(&(truth * m.inverse())),
            }));
        }
    }
    println!("{}", serde_json::Value::Array(out));
    Ok(())
}
