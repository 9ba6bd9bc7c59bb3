//! The GPU backend on wgpu. (Being written.)

use thiserror::Error;

/// GPU failures.
#[derive(Debug, Error)]
pub enum GpuError {
    /// No usable adapter.
    #[error("no GPU adapter: {0}")]
    NoAdapter(String),
}
