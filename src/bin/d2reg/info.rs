//! `d2reg info FILE [--json]`. (Being written.)

use std::path::PathBuf;

/// Arguments of `d2reg info`.
#[derive(clap::Args)]
pub struct InfoArgs {
    /// The point cloud file.
    pub file: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(_args: &InfoArgs) -> Result<(), d2reg::Error> {
    Err(d2reg::Error::InvalidInput("info is not written yet".into()))
}
